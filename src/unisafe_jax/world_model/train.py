"""World-model training: jitted ``lax.scan`` chunks of Adam steps inside the shared host loop
(:func:`unisafe_jax.training.run_loop`: tqdm, JSONL metrics, resumable orbax checkpoints).

On CPU the K steps of a chunk run as a host loop over one jitted step instead (``scan_chunk``):
XLA:CPU executes convolutions inside a while loop ~8x slower (measured: 6.5 s vs 0.84 s per
step, quick config, 64x64, batch 16 x 16). Both give identical results.

Training state (a dict pytree, checkpointed whole): ``params``, ``opt_state``, ``step`` (int32),
``key`` (uint32 PRNG key). Each step splits ``key`` into a window-sampling key, an ensemble
member (EnsembleRSSM only) and a model-sampling key, so a resumed run continues the same RNG
stream and reproduces an uninterrupted run exactly.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.world_model import checkpoint as ckpt
from unisafe_jax.world_model import sampler
from unisafe_jax.world_model.config import TrainConfig, WorldModelConfig
from unisafe_jax.world_model.model import failure_class_weights, init_world_model, world_model_loss
from unisafe_jax.world_model.rssm import num_heads


def make_optimizer(train_config: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping then Adam."""
    return optax.chain(optax.clip_by_global_norm(train_config.grad_clip),
                       optax.adam(train_config.lr, eps=train_config.adam_eps))


def init_train_state(config: WorldModelConfig, train_config: TrainConfig, key) -> dict:
    """Fresh training state (jitted: one compilation per config)."""
    return _init_train_state(config, dataclasses.replace(train_config, steps=0, chunk=0, checkpoint_every=0,
                                                         keep_checkpoints=0), key)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init_train_state(config: WorldModelConfig, train_config: TrainConfig, key) -> dict:
    k_init, k_run = jax.random.split(key)
    params = init_world_model(config, k_init)
    return {"params": params, "opt_state": make_optimizer(train_config).init(params),
            "step": jnp.zeros((), jnp.int32), "key": k_run}


def train_step(config: WorldModelConfig, train_config: TrainConfig, state: dict, data: dict, starts,
               class_weights) -> tuple[dict, dict]:
    """One Adam step on a freshly sampled batch of windows."""
    key, k_batch, k_member, k_model = jax.random.split(state["key"], 4)
    batch = sampler.sample_windows(data, starts, k_batch, train_config.batch_size, train_config.seq_len)
    member = jax.random.randint(k_member, (), 0, num_heads(config)) if config.ensemble_heads else None
    grad_fn = jax.value_and_grad(world_model_loss, has_aux=True)
    (_, metrics), grads = grad_fn(state["params"], config, batch, k_model, class_weights, member)
    updates, opt_state = make_optimizer(train_config).update(grads, state["opt_state"], state["params"])
    metrics["grad_norm"] = optax.tree.norm(grads)
    return {"params": optax.apply_updates(state["params"], updates), "opt_state": opt_state,
            "step": state["step"] + 1, "key": key}, metrics


def make_train_chunk(config: WorldModelConfig, train_config: TrainConfig, num_steps: int):
    """``(state, data, starts, class_weights) -> (state, mean metrics)`` of ``num_steps`` steps: one
    jitted ``lax.scan`` (GPU / TPU), or on CPU a host loop over one jitted step (see ``scan_chunk``).

    Cached on the fields that change the computation, so runs differing only in length or
    bookkeeping (steps, checkpoint_every, ...) share one compilation."""
    relevant = dataclasses.replace(train_config, steps=0, chunk=0, checkpoint_every=0, keep_checkpoints=0)
    if not _use_scan(relevant):
        relevant = dataclasses.replace(relevant, scan_chunk="loop")
    return _make_train_chunk(config, relevant, int(num_steps))


def _use_scan(train_config: TrainConfig) -> bool:
    if train_config.scan_chunk == "auto":
        return jax.default_backend() != "cpu"
    return train_config.scan_chunk == "scan"


@functools.lru_cache(maxsize=16)
def _make_train_chunk(config: WorldModelConfig, train_config: TrainConfig, num_steps: int):
    if not _use_scan(train_config):
        step = _jitted_step(config, train_config)

        def loop(state, data, starts, class_weights):
            rows = []
            for _ in range(num_steps):
                state, m = step(state, data, starts, class_weights)
                rows.append(m)
            return state, jax.tree_util.tree_map(lambda *x: jnp.mean(jnp.stack(x)), *rows)

        return loop

    def chunk(state, data, starts, class_weights):
        def body(s, _):
            return train_step(config, train_config, s, data, starts, class_weights)

        state, metrics = jax.lax.scan(body, state, None, length=num_steps)
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    return jax.jit(chunk, donate_argnums=(0,))


@functools.lru_cache(maxsize=16)
def _jitted_step(config: WorldModelConfig, train_config: TrainConfig):
    return jax.jit(functools.partial(train_step, config, train_config), donate_argnums=(0,))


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
    from unisafe_jax.training import run_loop
    from unisafe_jax.world_model.evaluate import evaluate_world_model

    data = sampler.device_dataset(config, train)
    if eval is not None:
        sampler.check_dataset(config, eval, "eval dataset")
    starts = sampler.valid_starts(train.length)
    class_weights = jnp.asarray(failure_class_weights(config, train.label, train.valid_mask()))
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        ckpt.write_configs(out_dir, config, train_config)
    state = init_train_state(config, train_config, key)
    chunks = {}

    def chunk(state, n):
        if n not in chunks:
            chunks[n] = make_train_chunk(config, train_config, n)
        return chunks[n](state, data, starts, class_weights)

    state, loop = run_loop(state, chunk, train_config.steps, train_config.chunk, workdir=out_dir,
                           progress=progress, desc="world model", progress_fn=progress_fn, checkpoint_every_s=None,
                           checkpoint_every_steps=train_config.checkpoint_every,
                           keep_checkpoints=train_config.keep_checkpoints, stop_after=stop_after,
                           postfix=("loss", "failure_acc"))
    out = {"train_steps": loop.steps, "resumed_from": loop.resumed_from, "steps_per_second": loop.steps_per_second,
           "history": loop.history, "seconds": loop.seconds}
    if eval is not None and loop.steps >= train_config.steps:
        out["eval"] = evaluate_world_model(state["params"], config, eval, jax.random.fold_in(key, 1))
    return state["params"], out
