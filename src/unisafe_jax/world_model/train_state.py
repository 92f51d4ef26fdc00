"""The world model's training state: the optimiser and a fresh state (one, or S stacked seeds).

A dict pytree, checkpointed whole: ``params``, ``opt_state``, ``step`` (int32), ``key`` (uint32
PRNG key). Shared by the trainer (:mod:`unisafe_jax.world_model.train`) and the checkpoint loader
(:func:`unisafe_jax.world_model.checkpoint.load_world_model`, which restores into its shape).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax

from unisafe_jax.world_model.config import TrainConfig, WorldModelConfig
from unisafe_jax.world_model.model import init_world_model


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


def init_train_states(config: WorldModelConfig, train_config: TrainConfig, keys) -> dict:
    """S fresh training states stacked on a leading axis (one per key of ``keys`` (S, 2)). Each is
    :func:`init_train_state` of its key (initialised one by one, not under ``vmap``: the RBG draws of
    the initialisers are not vmap-invariant, and seed i must start where a single run starts)."""
    states = [init_train_state(config, train_config, k) for k in jnp.asarray(keys)]
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
