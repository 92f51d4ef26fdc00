"""What can the world model's encoder *see*? A supervised ceiling for a latent probe.

A latent probe (:func:`unisafe_jax.evaluation.dubins_imagination.latent_pose_probe`) that finds little
of a state variable in the posterior leaves two explanations: the world model's loss drops it, or the
encoder architecture cannot read it from these frames with this much data at all. This module tells
them apart: it trains **the world model's own encoder architecture** (``config``'s
:class:`~unisafe_jax.world_model.networks.MultiEncoder`, fresh weights) plus a one-hidden-layer head,
*supervised* on the privileged target, with Adam on the mean squared error, and scores R² on held-out
frames at a list of train steps. A held-out R² near 0 while the training loss falls means the encoder
memorises these frames without reading the variable (issue 29: the quick encoder reads the heading of a held-out
32² frame at R² −0.01 after training on 3 200 quick frames, at 0.83 on 24 000): then an unsupervised loss on the same
data is unlikely to put it in the latent either.

Single frames only (no recurrence), so what it measures is perception, not the integration of motion
the posterior can add (:func:`~unisafe_jax.evaluation.dubins_imagination.latent_pose_probe` reads both).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from unisafe_jax.metrics import r_squared
from unisafe_jax.world_model.config import WorldModelConfig
from unisafe_jax.data.dubins_pose import pose_target
from unisafe_jax.world_model.model import encoder_module


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """Optimisation of the supervised encoder: ``steps`` Adam steps of ``batch_size`` frames at ``lr``,
    scored at ``milestones`` (default: ``steps`` alone) and at the end."""

    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-3
    hidden: int = 256
    milestones: tuple[int, ...] = ()
    eval_batch: int = 1024

    def __post_init__(self):
        for name in ("steps", "batch_size", "hidden", "eval_batch"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"PerceptionConfig.{name} must be an int >= 1, got {v!r}")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"PerceptionConfig.lr must be a finite number > 0, got {self.lr!r}")
        if any(not isinstance(m, (int, np.integer)) or not 1 <= m <= self.steps for m in self.milestones):
            raise ValueError(f"PerceptionConfig.milestones must lie in [1, steps = {self.steps}], got "
                             f"{self.milestones}")


class _Reader(nn.Module):
    """The world model's encoder + Dense(hidden) + SiLU + Dense(K)."""

    config: WorldModelConfig
    hidden: int
    out: int

    @nn.compact
    def __call__(self, obs):
        e = encoder_module(self.config)(obs)
        return nn.Dense(self.out)(nn.silu(nn.Dense(self.hidden)(e)))


def _check(obs: dict, target, config: WorldModelConfig, where: str):
    target = np.asarray(target, np.float32)
    if target.ndim != 2 or target.shape[0] < 2:
        raise ValueError(f"perception_ceiling: {where} target must be (M, K) with M >= 2, got {target.shape}")
    for k, shape, _ in config.obs_spec:
        if k not in obs:
            raise ValueError(f"perception_ceiling: {where} observations lack key {k!r} of the world model's obs_spec")
        got = tuple(np.shape(obs[k]))
        if got != (target.shape[0],) + tuple(shape):
            raise ValueError(f"perception_ceiling: {where} obs[{k!r}] must be ({target.shape[0]}, "
                             f"{', '.join(map(str, shape))}) (one frame per target row), got {got}")
    return {k: jnp.asarray(obs[k]) for k, _, _ in config.obs_spec}, target


def perception_ceiling(config: WorldModelConfig, key, train_obs: dict, train_target, eval_obs: dict,
                       eval_target, pconfig: PerceptionConfig = PerceptionConfig(),
                       names: Sequence[str] | None = None) -> dict:
    """Train the world model's encoder architecture supervised on ``train_target`` and score it.

    ``train_obs`` / ``eval_obs``: observation dicts of single frames ``{key: (M, *shape)}`` as in
    ``config.obs_spec``; targets ``(M, K)`` float. Returns ``rows``: one per milestone with ``step``,
    ``train_mse`` (standardised units, the mean of the chunk's last 50 batches), ``r2`` {name: held-out R²} (``names`` default ``t0 … t{K-1}``),
    and the counts ``train_frames`` / ``eval_frames``. Deterministic given ``key``."""
    train_obs, y = _check(train_obs, train_target, config, "train")
    eval_obs, y_eval = _check(eval_obs, eval_target, config, "eval")
    k_out = y.shape[1]
    if y_eval.shape[1] != k_out:
        raise ValueError(f"perception_ceiling: train and eval targets differ in width ({k_out} vs {y_eval.shape[1]})")
    names = tuple(names) if names is not None else tuple(f"t{i}" for i in range(k_out))
    if len(names) != k_out:
        raise ValueError(f"perception_ceiling: {len(names)} names for {k_out} target columns")
    # standardised targets: every column weighs the same in the loss
    mu, sd = y.mean(0), y.std(0) + 1e-6
    y_std = jnp.asarray((y - mu) / sd)
    net = _Reader(config, pconfig.hidden, k_out)
    k_init, k_batch = jax.random.split(key)
    params = net.init(k_init, jax.tree.map(lambda v: v[:1], train_obs))
    opt = optax.adam(pconfig.lr)
    opt_state = opt.init(params)
    n = y.shape[0]

    @jax.jit
    def chunk(params, opt_state, keys, frames, targets):
        # the frames are arguments, not closed-over constants: XLA would embed them in the program
        def step(carry, k):
            p, s = carry
            i = jax.random.randint(k, (pconfig.batch_size,), 0, n)
            batch = jax.tree.map(lambda v: v[i], frames)
            loss, g = jax.value_and_grad(lambda p: jnp.mean((net.apply(p, batch) - targets[i]) ** 2))(p)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), loss
        (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), keys)
        return params, opt_state, jnp.mean(losses[-min(50, keys.shape[0]):])

    predict = jax.jit(lambda p, o: net.apply(p, o))

    def score(p):
        m = y_eval.shape[0]
        out = np.concatenate([np.asarray(predict(p, jax.tree.map(lambda v: v[a:a + pconfig.eval_batch], eval_obs)))
                              for a in range(0, m, pconfig.eval_batch)])
        r2 = np.atleast_1d(r_squared(out * sd + mu, y_eval))
        return {nm: float(v) for nm, v in zip(names, r2)}

    marks = sorted(set(int(m) for m in pconfig.milestones) | {pconfig.steps})
    keys = jax.random.split(k_batch, pconfig.steps)
    rows, done = [], 0
    for m in marks:
        params, opt_state, loss = chunk(params, opt_state, keys[done:m], train_obs, y_std)
        done = m
        rows.append({"step": m, "train_mse": float(loss), "r2": score(params)})
    return {"rows": rows, "train_frames": int(n), "eval_frames": int(y_eval.shape[0]), "names": list(names),
            "config": dataclasses.asdict(pconfig)}


def dubins_pose_frames(traj, image_key: str = "image") -> tuple[dict, np.ndarray]:
    """Every valid frame of Dubins trajectories and its pose: ``({image_key: (M, S, S, 3)}, (M, 4))``
    with the target ``(x, y, cos theta, sin theta)``."""
    target = pose_target(traj.state, "dubins_pose_frames")                       # (N, T, 4)
    if image_key not in traj.obs:
        raise ValueError(f"dubins_pose_frames: trajectories have no {image_key!r} observation "
                         f"(keys {sorted(traj.obs)})")
    valid = np.asarray(traj.valid_mask(), bool)
    return {image_key: np.asarray(traj.obs[image_key])[valid]}, target[valid].astype(np.float32)


def pose_ceiling_summary(result: dict) -> list[dict]:
    """Rows ``{step, train_mse, position_r2, heading_r2}`` of a Dubins :func:`perception_ceiling` result
    (names x, y, cos, sin)."""
    out = []
    for r in result["rows"]:
        q = r["r2"]
        out.append({"step": r["step"], "train_mse": r["train_mse"],
                    "position_r2": float(np.mean([q["x"], q["y"]])), "heading_r2": float(np.mean([q["cos"], q["sin"]]))})
    return out


__all__ = ["PerceptionConfig", "perception_ceiling", "dubins_pose_frames", "pose_ceiling_summary"]
