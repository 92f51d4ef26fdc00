"""The world-model stage as one function: ``fit(config, train_config, key, trajectories) -> WorldModel``.

:class:`WorldModel` bundles the RSSM's parameters with its configuration and training metrics and
offers what later stages need: ``encode`` (posterior latents of whole trajectories), ``imagine``
(prior rollouts), ``observe`` / ``failure_margin``, and ``save`` / ``load``. A training directory
written by :func:`fit` with a ``workdir`` (or by ``experiments.train_world_model``) loads too.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import numpy as np

from unisafe_jax.world_model.config import TrainConfig, WorldModelConfig


@dataclasses.dataclass(frozen=True)
class WorldModel:
    """A trained world model. ``params``: the parameter pytree; ``metrics``: training (and, after
    :func:`evaluate`, held-out) figures."""

    config: WorldModelConfig
    params: Any
    metrics: dict = dataclasses.field(default_factory=dict)

    def encode(self, traj, key=None, sample: bool = False, batch_size: int = 32) -> dict:
        """Posterior latents of every step of a Trajectories: feat (N, T, F), deter, stoch, margin
        (numpy). ``sample=False``: posterior means (what the filter uses)."""
        from unisafe_jax.world_model.evaluate import encode_trajectories

        return encode_trajectories(self.params, self.config, traj, batch_size,
                                   jax.random.PRNGKey(0) if key is None else key, sample=sample)

    def observe(self, obs: dict, action, is_first, key=None, sample: bool = False):
        """(posterior, prior) RSSM states (B, T) of observation sequences (see ``model.observe``)."""
        import chex

        from unisafe_jax.world_model.model import observe

        chex.assert_rank([action, is_first], [3, 2])
        chex.assert_axis_dimension(action, -1, self.config.action_dim)
        chex.assert_equal_shape_prefix([action, is_first], 2)

        return observe(self.params, self.config, obs, action, is_first,
                       jax.random.PRNGKey(0) if key is None else key, sample)

    def imagine(self, start, key=None, actions=None, policy=None, horizon: int | None = None,
                sample: bool = False):
        """Prior rollout from RSSM states ``start`` (B,): ``(states (B, H), actions (B, H, A))``."""
        from unisafe_jax.world_model.rssm import imagine

        return imagine(self.params, self.config, start, jax.random.PRNGKey(0) if key is None else key,
                       actions=actions, policy=policy, horizon=horizon, sample=sample)

    def failure_margin(self, feat):
        """l_z(z) in [-1, 1] of features (..., F); negative = predicted failure."""
        import chex

        from unisafe_jax.world_model.config import feat_dim
        from unisafe_jax.world_model.model import failure_margin

        chex.assert_axis_dimension(feat, -1, feat_dim(self.config))

        return failure_margin(self.params, self.config, feat)

    def save(self, directory) -> Path:
        """``config.json``, ``params/`` (orbax, parameters only: no optimiser state) and
        ``world_model.json`` (metrics) in ``directory``."""
        import orbax.checkpoint as ocp

        from unisafe_jax.io import write_json
        from unisafe_jax.world_model.config import config_to_dict

        d = Path(directory).absolute()
        d.mkdir(parents=True, exist_ok=True)
        write_json(d / "config.json", config_to_dict(self.config))
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(d / "params", jax.device_get(self.params), force=True)
        write_json(d / "world_model.json", {k: v for k, v in self.metrics.items() if k != "history"})
        return d

    @classmethod
    def load(cls, directory, step: int | None = None) -> "WorldModel":
        """A directory written by :meth:`save`, or a training directory (its newest checkpoint, or
        ``step``)."""
        from unisafe_jax.io import read_json
        from unisafe_jax.world_model.checkpoint import load_world_model
        from unisafe_jax.world_model.config import config_from_dict
        from unisafe_jax.world_model.model import init_world_model

        d = Path(directory).absolute()
        metrics = read_json(d / "world_model.json") if (d / "world_model.json").exists() else {}
        if (d / "params").is_dir() and step is None:
            from unisafe_jax.checkpoints import restore_params

            config = config_from_dict(read_json(d / "config.json"))
            abstract = jax.eval_shape(lambda k: init_world_model(config, k), jax.random.PRNGKey(0))
            return cls(config, restore_params(d / "params", abstract), metrics)
        params, config = load_world_model(d, step)
        return cls(config, params, metrics)


def fit(config: WorldModelConfig, train_config: TrainConfig, key, trajectories, *, workdir=None,
        progress: bool = True, progress_fn=None) -> WorldModel:
    """Train the RSSM + failure head on ``trajectories`` (resumable in ``workdir``) -> WorldModel.

    ``metrics``: train_steps, steps_per_second (first, compiling chunk left out), resumed_from,
    seconds, history (per-chunk means)."""
    from unisafe_jax.world_model.train import train_world_model

    params, metrics = train_world_model(config, train_config, key, trajectories, None, workdir, progress=progress,
                                        progress_fn=progress_fn)
    return WorldModel(config, params, metrics)


def fit_seeds(config: WorldModelConfig, train_config: TrainConfig, keys, trajectories, *, workdir=None,
              progress: bool = True, progress_fn=None) -> list[WorldModel]:
    """S world models trained together by one ``jit(vmap(step))`` (each its own parameters, optimiser
    state, data stream and key; datasets of equal shape) -> one WorldModel per seed."""
    from unisafe_jax.world_model.train import train_world_models

    params, metrics = train_world_models(config, train_config, keys, trajectories, workdir, progress=progress,
                                         progress_fn=progress_fn)
    return [WorldModel(config, p, {**metrics, "seed_index": i}) for i, p in enumerate(params)]


def evaluate_model(world_model: WorldModel, held_out, key, horizon: int = 20, context: int = 5,
                   probes: dict | None = None, probe_data=None) -> dict:
    """Held-out figures: failure accuracy / balanced accuracy, reconstruction and per-step
    imagination MSE (:func:`~unisafe_jax.world_model.evaluate.evaluate_world_model`), plus one entry
    per task probe: ``probes`` maps a name to ``fn(params, config, trajectories, key) -> dict`` (e.g.
    :func:`unisafe_jax.evaluation.dubins_imagination.dubins_probes`), run on ``probe_data``
    (default: ``held_out``)."""
    from unisafe_jax.world_model.evaluate import evaluate_world_model

    ev = evaluate_world_model(world_model.params, world_model.config, held_out, key, horizon=horizon,
                              context=context)
    data = held_out if probe_data is None else probe_data
    for i, (name, fn) in enumerate(sorted((probes or {}).items())):
        ev[name] = fn(world_model.params, world_model.config, data, jax.random.fold_in(key, 7 + i))
    return ev


def check_milestones(milestones) -> list[int]:
    """``milestones`` as a list of ints, or ValueError unless they are strictly increasing train-step
    counts >= 1 (what :func:`learning_curve` accepts)."""
    ms = [int(m) for m in milestones]
    if not ms or any(m < 1 for m in ms) or any(b <= a for a, b in zip(ms, ms[1:])):
        raise ValueError(f"milestones must be strictly increasing train-step counts >= 1, got {list(milestones)}")
    return ms


def learning_curve(config: WorldModelConfig, train_config: TrainConfig, key, trajectories, milestones, evaluate, *,
                   workdir, progress: bool = True, done: dict | None = None, on_row=None) -> list[dict]:
    """Train one world model through increasing ``milestones`` (train steps) and score it at each.

    ``evaluate(world_model, step) -> dict`` scores the model at every milestone; the result is a list
    of ``{"step": m, "train_seconds": cumulative s, "steps_per_second": ..., **evaluate(...)}`` in
    milestone order, each also passed to ``on_row(row)`` as it comes (to write partial results).
    Training is one run in ``workdir`` (required: each milestone resumes the previous checkpoint, so
    the model at step m is the one a single run of m steps gives -- every preset's learning rate is
    constant). ``done`` maps milestones to rows already measured (a resumed curve): they are returned
    as they are, and training goes on only as far as the last milestone not in ``done``."""
    if workdir is None:
        raise ValueError("learning_curve needs a workdir: each milestone resumes the previous one's checkpoint")
    ms = check_milestones(milestones)
    done = {int(k): v for k, v in (done or {}).items()}
    rows, seconds = [], 0.0
    for m in ms:
        if m in done:
            rows.append(done[m])
            seconds = float(done[m].get("train_seconds", seconds))
            continue
        wm = fit(config, dataclasses.replace(train_config, steps=m), key, trajectories, workdir=workdir,
                 progress=progress)
        if wm.metrics["train_steps"] != m:
            raise ValueError(f"{workdir}: its checkpoint is at step {wm.metrics['train_steps']}, past the milestone "
                             f"{m}; a curve cannot go back -- use a fresh workdir")
        seconds += float(wm.metrics["seconds"])
        row = {"step": m, "train_seconds": seconds, "steps_per_second": wm.metrics["steps_per_second"],
               **evaluate(wm, m)}
        rows.append(row)
        if on_row is not None:
            on_row(row)
    return rows


__all__ = ["WorldModel", "fit", "fit_seeds", "evaluate_model", "learning_curve"]
