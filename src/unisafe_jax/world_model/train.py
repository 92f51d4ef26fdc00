"""World-model training: jitted ``lax.scan`` chunks of Adam steps inside the shared host loop
(:func:`unisafe_jax.training.run_loop`: tqdm, JSONL metrics, resumable orbax checkpoints).

On CPU the K steps of a chunk run by default as a host loop over one jitted step instead
(``scan_chunk="auto"``): XLA:CPU executes 4x4 convolutions inside a while loop ~8x slower
(measured: 6.5 s vs 0.84 s per step, 64x64, batch 16 x 16). The ``quick`` preset's kernel-2
convolutions are matmuls (``PatchConv``), which run as fast inside the loop, so its TrainConfig sets
``scan_chunk="scan"`` (1.4x the host loop on a 2-core CPU). Both give identical results.

Training state (a dict pytree, checkpointed whole; :mod:`unisafe_jax.world_model.train_state`):
``params``, ``opt_state``, ``step`` (int32), ``key`` (uint32 PRNG key). Each step splits ``key``
into a window-sampling key, an ensemble member (EnsembleRSSM only) and a model-sampling key, so a
resumed run continues the same RNG stream and reproduces an uninterrupted run exactly.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.sharding import constrain_batch, num_shards, per_device, replicate, shard_batch
from unisafe_jax.world_model import checkpoint as ckpt
from unisafe_jax.world_model import sampler
from unisafe_jax.world_model.config import TrainConfig, WorldModelConfig, conv_impl
from unisafe_jax.world_model.model import failure_class_weights, world_model_loss
from unisafe_jax.world_model.rssm import num_heads
from unisafe_jax.world_model.train_state import init_train_state, init_train_states, make_optimizer


def train_step(config: WorldModelConfig, train_config: TrainConfig, state: dict, data: dict, starts,
               class_weights, shard_windows: bool = True) -> tuple[dict, dict]:
    """One Adam step on a freshly sampled batch of windows. Inside
    :func:`unisafe_jax.sharding.data_parallel` the windows are split over the devices
    (``shard_windows``; vmapped seeds placed one per device pass False)."""
    key, k_batch, k_member, k_model = jax.random.split(state["key"], 4)
    batch = sampler.sample_windows(data, starts, k_batch, train_config.batch_size, train_config.seq_len)
    if shard_windows:
        batch = constrain_batch(batch)
    member = jax.random.randint(k_member, (), 0, num_heads(config)) if config.ensemble_heads else None
    grad_fn = jax.value_and_grad(world_model_loss, has_aux=True)
    (_, metrics), grads = grad_fn(state["params"], config, batch, k_model, class_weights, member)
    updates, opt_state = make_optimizer(train_config).update(grads, state["opt_state"], state["params"])
    metrics["grad_norm"] = optax.tree.norm(grads)
    return {"params": optax.apply_updates(state["params"], updates), "opt_state": opt_state,
            "step": state["step"] + 1, "key": key}, metrics


def make_train_chunk(config: WorldModelConfig, train_config: TrainConfig, num_steps: int, seeds: bool = False,
                     shard_windows: bool = True):
    """``(state, data, starts, class_weights) -> (state, mean metrics)`` of ``num_steps`` steps: one
    jitted ``lax.scan`` (GPU / TPU), or on CPU a host loop over one jitted step (see ``scan_chunk``).

    ``seeds``: every argument carries a leading seed axis and the step is ``vmap``-ed over it -- S
    world models (own parameters, optimiser state, data stream and key) in one jitted step.
    Cached on the fields that change the computation, so runs differing only in length or
    bookkeeping (steps, checkpoint_every, ...) share one compilation. ``shard_windows``: see
    :func:`train_step`."""
    relevant = dataclasses.replace(train_config, steps=0, chunk=0, checkpoint_every=0, keep_checkpoints=0)
    if not _use_scan(relevant):
        relevant = dataclasses.replace(relevant, scan_chunk="loop")
    # conv_impl "auto": im2col + batched matmuls for vmapped seeds (per-seed convs would be grouped convs)
    config = dataclasses.replace(config, conv_impl=conv_impl(config, vmapped_seeds=bool(seeds)))
    return _make_train_chunk(config, relevant, int(num_steps), bool(seeds), bool(shard_windows))


def _use_scan(train_config: TrainConfig) -> bool:
    if train_config.scan_chunk == "auto":
        return jax.default_backend() != "cpu"
    return train_config.scan_chunk == "scan"


@functools.lru_cache(maxsize=16)
def _make_train_chunk(config: WorldModelConfig, train_config: TrainConfig, num_steps: int, seeds: bool = False,
                      shard_windows: bool = True):
    if not _use_scan(train_config):
        step = _jitted_step(config, train_config, seeds, shard_windows)

        def loop(state, data, starts, class_weights):
            rows = []
            for _ in range(num_steps):
                state, m = step(state, data, starts, class_weights)
                rows.append(m)
            return state, jax.tree_util.tree_map(lambda *x: jnp.mean(jnp.stack(x)), *rows)

        return loop

    step = _step_fn(config, train_config, seeds, shard_windows)

    def chunk(state, data, starts, class_weights):
        def body(s, _):
            return step(s, data, starts, class_weights)

        state, metrics = jax.lax.scan(body, state, None, length=num_steps)
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    return jax.jit(chunk, donate_argnums=(0,))


@functools.lru_cache(maxsize=16)
def _jitted_step(config: WorldModelConfig, train_config: TrainConfig, seeds: bool = False,
                 shard_windows: bool = True):
    return jax.jit(_step_fn(config, train_config, seeds, shard_windows), donate_argnums=(0,))


def _step_fn(config, train_config, seeds: bool, shard_windows: bool):
    """The step of one model, of S vmapped models (``seeds``), or of S models split over the devices
    (``seeds`` and not ``shard_windows``: one group of seeds per device, no communication)."""
    step = functools.partial(train_step, config, train_config, shard_windows=shard_windows)
    if not seeds:
        return step
    return jax.vmap(step) if shard_windows else per_device(jax.vmap(step))


def _pad_to(x, n: int, t: int | None):
    """Zero-pad ``x`` (N, [T, ...]) to (n, [t, ...]): padding rows are never sampled."""
    pad = [(0, n - x.shape[0])] + ([(0, t - x.shape[1])] if t is not None and x.ndim >= 2 else [])
    pad += [(0, 0)] * (x.ndim - len(pad))
    return jnp.pad(x, pad)


def stack_datasets(config: WorldModelConfig, trajectories) -> tuple[dict, jax.Array, jax.Array]:
    """(data, starts, class_weights) of S datasets stacked on a leading seed axis. Datasets of
    different sizes (trajectories x steps) are zero-padded to the largest; each seed's window sampler
    draws only from its own valid starts (``data["num_starts"]``, traced), so padding is never seen."""
    datas = [sampler.device_dataset(config, t) for t in trajectories]
    shapes = [tuple(d["action"].shape) for d in datas]
    if len({s[2:] for s in shapes}) != 1:
        raise ValueError(f"seeds' datasets differ in their action size: {sorted(set(shapes))}")
    n, t = max(s[0] for s in shapes), max(s[1] for s in shapes)
    datas = [{**jax.tree_util.tree_map(lambda x: _pad_to(x, n, t), {k: v for k, v in d.items() if k != "length"}),
              "length": _pad_to(d["length"], n, None)} for d in datas]
    counts = [int(np.sum(np.asarray(t.length))) for t in trajectories]
    starts = jnp.stack([sampler.valid_starts(t.length, pad_to=max(counts)) for t in trajectories])
    data = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *datas)
    data["num_starts"] = jnp.asarray(counts, jnp.int32)
    weights = jnp.stack([jnp.asarray(failure_class_weights(config, sampler.failure_targets(config, t), t.valid_mask()))
                           for t in trajectories])
    return data, starts, weights


def _train(config, train_config, state, data, starts, weights, seeds: bool, out_dir, progress, progress_fn,
           stop_after, desc):
    """The host loop shared by one and several (vmapped) world models -> (state, LoopResult)."""
    from unisafe_jax.training import run_loop

    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        ckpt.write_configs(out_dir, config, train_config)
    chunks = {}
    # Several devices (unisafe_jax.sharding.data_parallel): vmapped seeds go one group per device when
    # they divide evenly (no communication at all); otherwise every model's windows are split.
    seed_axis = seeds and num_shards() > 1 and int(starts.shape[0]) % num_shards() == 0
    if seed_axis:
        state, data, starts, weights = shard_batch((state, data, starts, weights))
    else:
        state, data, starts, weights = replicate((state, data, starts, weights))

    def chunk(state, n):
        if n not in chunks:
            chunks[n] = make_train_chunk(config, train_config, n, seeds=seeds, shard_windows=not seed_axis)
        return chunks[n](state, data, starts, weights)

    return run_loop(state, chunk, train_config.steps, train_config.chunk, workdir=out_dir, progress=progress,
                    desc=desc, progress_fn=progress_fn, checkpoint_every_s=None,
                    checkpoint_every_steps=train_config.checkpoint_every,
                    keep_checkpoints=train_config.keep_checkpoints, stop_after=stop_after,
                    postfix=("loss", "failure_acc"))


def train_world_model(config: WorldModelConfig, train_config: TrainConfig, key, train: Trajectories,
                      eval: Trajectories | None = None, out_dir=None, progress: bool = True,
                      stop_after: int | None = None, progress_fn=None):
    """Train (or resume training in ``out_dir``) for ``train_config.steps`` steps.

    Returns ``(params, metrics)``; metrics has ``train_steps``, ``steps_per_second`` (excluding the
    first, compiling chunk), ``resumed_from``, ``history`` (per-chunk means) and, with ``eval``,
    ``eval`` (:func:`unisafe_jax.world_model.evaluate.evaluate_world_model`). ``stop_after`` ends
    the host loop after that many chunks (a deterministic stand-in for an interrupted run). The
    host loop is :func:`unisafe_jax.training.run_loop` (``out_dir``: its workdir).
    """
    from unisafe_jax.world_model.evaluate import evaluate_world_model

    data = sampler.device_dataset(config, train)
    if eval is not None:
        sampler.check_dataset(config, eval, "eval dataset")
    weights = jnp.asarray(failure_class_weights(config, sampler.failure_targets(config, train), train.valid_mask()))
    state, loop = _train(config, train_config, init_train_state(config, train_config, key), data,
                         sampler.valid_starts(train.length), weights, False, out_dir, progress, progress_fn,
                         stop_after, "world model")
    out = {"train_steps": loop.steps, "resumed_from": loop.resumed_from, "steps_per_second": loop.steps_per_second,
           "history": loop.history, "seconds": loop.seconds}
    if eval is not None and loop.steps >= train_config.steps:
        out["eval"] = evaluate_world_model(state["params"], config, eval, jax.random.fold_in(key, 1))
    return state["params"], out


def train_world_models(config: WorldModelConfig, train_config: TrainConfig, keys, trajectories, out_dir=None,
                       progress: bool = True, progress_fn=None, stop_after: int | None = None):
    """S world models (one per key and dataset) trained by one vmapped step -> (list of params,
    metrics). Each seed has its own parameters, optimiser state, data stream and key; seed i
    reproduces :func:`train_world_model` with ``keys[i]`` and ``trajectories[i]`` up to floating-point
    reassociation. ``out_dir``: one resumable run of the stacked state."""
    keys = jnp.asarray(keys)
    if keys.shape[0] != len(trajectories):
        raise ValueError(f"{keys.shape[0]} keys but {len(trajectories)} datasets")
    data, starts, weights = stack_datasets(config, trajectories)
    state, loop = _train(config, train_config, init_train_states(config, train_config, keys), data, starts, weights,
                         True, out_dir, progress, progress_fn, stop_after, f"world models x{len(trajectories)}")
    params = [jax.tree_util.tree_map(lambda x: x[i], state["params"]) for i in range(len(trajectories))]
    return params, {"train_steps": loop.steps, "resumed_from": loop.resumed_from, "seeds": len(trajectories),
                    "steps_per_second": loop.steps_per_second, "model_steps_per_second":
                        loop.steps_per_second * len(trajectories), "history": loop.history, "seconds": loop.seconds}
