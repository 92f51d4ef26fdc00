"""Double DQN for the discounted safety Bellman equation (discrete actions), trained in imagination.

Paper / authors' settings (the ``paper`` preset): Q-net [100, 100] ReLU, AdamW 1e-3, gamma 0.9999,
batch 256, 50k updates, buffer 20k, soft target updates tau = 0.01, smooth-L1 loss.
One *iteration* = one imagined step of ``num_envs`` parallel rollouts (epsilon-greedy on the
online Q) appended to the replay buffer, then ``updates_per_step`` gradient updates. The whole
loop runs as ``lax.scan`` inside ``jit``; :func:`ddqn_train` wraps chunks of it with progress,
logging and resumable orbax checkpoints.

Target (Double DQN): ``a* = argmax_a Q_online(z', a)``, ``V' = Q_target(z', a*)``,
``y = safety_target(l', V', gamma, terminal)``. gamma stays the authors' 0.9999 (issue 30): with the
imagined episode ending at its 20-step horizon (``env.time_limit="terminal"``, the default) the
horizon, not gamma, bounds what the value remembers -- ``gamma ** 20 = 0.998`` -- and the toy
model of :mod:`unisafe_jax.evaluation.exceedance` tolerates an i.i.d. exceedance rate of 2.9 % at
gamma 0.9999 (3.3 % at 0.99, 5.1 % at 0.95), against 0.008 % with the old bootstrapped time limit.
Outputs: ``Q(z, .)`` (B, nA), ``V(z) = max_a Q``,
``pi_safe(z) = argmax_a Q``.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from unisafe_jax.reachability.bellman import safety_target
from unisafe_jax.reachability.conservative import (
    CONSERVATIVE,
    combo_penalty_discrete,
    cql_penalty_discrete,
    split_batch,
)
from unisafe_jax.reachability.env import EnvState, ImaginationEnv, Transition, transition_example
from unisafe_jax.reachability.networks import QNetwork
from unisafe_jax.reachability.replay import (
    ReplayState,
    make_batch_fn,
    replay_add,
    replay_init,
)
from unisafe_jax.reachability.training import run_training
from unisafe_jax.sharding import constrain_batch


@dataclasses.dataclass(frozen=True)
class DDQNConfig:
    hidden: tuple[int, ...] = (100, 100)
    learning_rate: float = 1e-3
    weight_decay: float = 1e-2          # torch AdamW default (authors' optimiser)
    max_grad_norm: float = 10.0
    gamma: float = 0.9999
    batch_size: int = 256
    num_updates: int = 50_000
    buffer_size: int = 20_000
    tau: float = 0.01
    huber_delta: float = 1.0
    num_envs: int = 64                  # imagined rollouts advanced per iteration
    updates_per_step: int = 1
    warmup_steps: int = 0               # random-action iterations before learning (0: fill buffer once)
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_fraction: float = 0.5     # of num_updates
    chunk_updates: int = 1000           # updates per jitted call (progress / checkpoint granularity)
    conservative: str = "none"          # "cql" (dataset only) | "combo" (imagined + dataset): conservative.py
    cql_alpha: float = 1.0              # weight of the CQL / COMBO penalty (used when conservative != "none")
    combo_real_ratio: float = 0.5       # COMBO: fraction of each batch drawn from the dataset

    def __post_init__(self):
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if min(self.batch_size, self.num_updates, self.buffer_size, self.num_envs, self.updates_per_step) < 1:
            raise ValueError("DDQNConfig sizes must be >= 1")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.conservative not in CONSERVATIVE:
            raise ValueError(f"conservative must be one of {CONSERVATIVE}, got {self.conservative!r}")
        if self.conservative == "combo":
            split_batch(self.batch_size, self.combo_real_ratio)


PRESETS = {
    "smoke": DDQNConfig(num_updates=300, buffer_size=2_000, batch_size=64, num_envs=32, chunk_updates=150),
    "quick": DDQNConfig(num_updates=20_000, num_envs=64, chunk_updates=2_000),
    "paper": DDQNConfig(),
}


@struct.dataclass
class DDQNState:
    params: Any
    target_params: Any
    opt_state: Any
    replay: ReplayState
    env_state: EnvState
    key: jax.Array
    updates: jax.Array       # () int32


def _net(config: DDQNConfig, env: ImaginationEnv) -> QNetwork:
    if not env.discrete:
        raise ValueError("DDQN needs a discrete-action env (env.num_actions set)")
    return QNetwork(hidden=tuple(config.hidden), num_actions=env.num_actions)


def _optimizer(config: DDQNConfig):
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                       optax.adamw(config.learning_rate, weight_decay=config.weight_decay))


def q_values(params, config: DDQNConfig, num_actions: int, obs: jax.Array) -> jax.Array:
    """Q(z, .): (B, F) -> (B, nA)."""
    return QNetwork(hidden=tuple(config.hidden), num_actions=num_actions).apply({"params": params}, obs)


def epsilon(config: DDQNConfig, updates) -> jax.Array:
    frac = jnp.clip(updates / max(1.0, config.eps_decay_fraction * config.num_updates), 0.0, 1.0)
    return config.eps_start + frac * (config.eps_end - config.eps_start)


def _collect(config, env, params, env_state, key, eps):
    """One epsilon-greedy imagined step of all rollouts -> (env_state', transitions (num_envs,))."""
    k_rand, k_explore, k_env = jax.random.split(key, 3)
    q = _net(config, env).apply({"params": params}, env_state.obs)
    greedy = jnp.argmax(q, axis=-1).astype(jnp.int32)
    rand = jax.random.randint(k_rand, greedy.shape, 0, env.num_actions, jnp.int32)
    action = jnp.where(jax.random.uniform(k_explore, greedy.shape) < eps, rand, greedy)
    return env.step(env_state, action, k_env)


def td_loss(config: DDQNConfig, net: QNetwork, params, target_params, batch: Transition, gamma):
    """Smooth-L1 Double-DQN safety loss and diagnostics."""
    q = net.apply({"params": params}, batch.obs)
    q_sa = jnp.take_along_axis(q, batch.action[:, None].astype(jnp.int32), axis=-1)[:, 0]
    q_next_online = net.apply({"params": params}, batch.next_obs)
    a_star = jnp.argmax(q_next_online, axis=-1)
    q_next_target = net.apply({"params": target_params}, batch.next_obs)
    v_next = jnp.take_along_axis(q_next_target, a_star[:, None], axis=-1)[:, 0]
    y = jax.lax.stop_gradient(safety_target(batch.margin, v_next, gamma, batch.terminal))
    loss = jnp.mean(optax.huber_loss(q_sa, y, delta=config.huber_delta))
    return loss, {"q_mean": jnp.mean(q_sa), "target_mean": jnp.mean(y), "q_all": q}


def _penalty(config: DDQNConfig, q_all: jax.Array, batch: Transition, n_real: int | None) -> jax.Array:
    """CQL: over the (dataset) batch; COMBO: down on the imagined rows, up on the first ``n_real``."""
    if config.conservative == "cql":
        return cql_penalty_discrete(q_all, batch.action)
    q_data = jnp.take_along_axis(q_all[:n_real], batch.action[:n_real, None].astype(jnp.int32), axis=-1)[:, 0]
    return combo_penalty_discrete(q_all[n_real:], q_data)


def _update(config, env, state_params, target_params, opt_state, batch, n_real=None):
    net = _net(config, env)
    tx = _optimizer(config)

    def loss_fn(p):
        loss, aux = td_loss(config, net, p, target_params, batch, config.gamma)
        total = loss
        aux = dict(aux)
        q_all = aux.pop("q_all")
        if config.conservative != "none":
            penalty = _penalty(config, q_all, batch, n_real)
            total = loss + config.cql_alpha * penalty
            aux["conservative"] = penalty
        aux["td_loss"] = loss
        return total, aux

    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state_params)
    upd, opt_state = tx.update(grads, opt_state, state_params)
    params = optax.apply_updates(state_params, upd)
    target_params = optax.incremental_update(params, target_params, config.tau)
    return params, target_params, opt_state, dict(aux, loss=loss)


def ddqn_init(config: DDQNConfig, env: ImaginationEnv, key: jax.Array) -> DDQNState:
    """Fresh networks, optimiser, env rollouts, and a replay buffer pre-filled with random actions."""
    return _init_jit(config, env, key)


@partial(jax.jit, static_argnums=0)
def _init_jit(config, env, key):
    net = _net(config, env)
    k_net, k_env, k_fill, key = jax.random.split(key, 4)
    params = net.init(k_net, jnp.zeros((1, env.obs_dim), jnp.float32))["params"]
    opt_state = _optimizer(config).init(params)
    replay = replay_init(transition_example(env), config.buffer_size)
    env_state = env.reset(k_env, config.num_envs)
    n_fill = config.warmup_steps or max(1, -(-min(config.buffer_size, 4 * config.batch_size) // config.num_envs))
    if config.conservative == "cql":
        n_fill = 1  # CQL never samples the replay buffer

    def fill(carry, k):
        env_state, replay = carry
        env_state, tr = _collect(config, env, params, env_state, k, 1.0)
        return (env_state, replay_add(replay, tr)), None

    (env_state, replay), _ = jax.lax.scan(fill, (env_state, replay), jax.random.split(k_fill, n_fill))
    return DDQNState(params=params, target_params=params, opt_state=opt_state, replay=replay,
                     env_state=env_state, key=key, updates=jnp.zeros((), jnp.int32))


def make_iteration(config: DDQNConfig, env: ImaginationEnv, dataset: Transition | None = None):
    """One iteration (collect + updates) as a scan body ``(state, _) -> (state, metrics)``.

    ``config.conservative``: "none" (imagined replay), "cql" (dataset transitions only: no
    imagination), "combo" (imagined + dataset transitions, COMBO penalty); see conservative.py.
    """
    collect = config.conservative != "cql"
    batch_fn = make_batch_fn(config, dataset)

    def iteration(state: DDQNState, _):
        key, k_col, k_upd = jax.random.split(state.key, 3)
        env_state, replay = state.env_state, state.replay
        if collect:
            env_state, tr = _collect(config, env, state.params, env_state, k_col, epsilon(config, state.updates))
            env_state = constrain_batch(env_state)  # rollouts split over devices (sharding.data_parallel)
            replay = replay_add(replay, tr)

        def one_update(carry, k):
            params, target_params, opt_state = carry
            batch, n_real = batch_fn(replay, k)
            batch = constrain_batch(batch)
            params, target_params, opt_state, m = _update(config, env, params, target_params, opt_state,
                                                          batch, n_real)
            return (params, target_params, opt_state), m

        (params, target_params, opt_state), m = jax.lax.scan(
            one_update, (state.params, state.target_params, state.opt_state),
            jax.random.split(k_upd, config.updates_per_step))
        m = jax.tree_util.tree_map(jnp.mean, m)
        m["epsilon"] = epsilon(config, state.updates)
        if collect:
            m["margin_mean"] = jnp.mean(tr.margin)
        new = DDQNState(params=params, target_params=target_params, opt_state=opt_state, replay=replay,
                        env_state=env_state, key=key, updates=state.updates + config.updates_per_step)
        return new, m

    return iteration


@partial(jax.jit, static_argnums=(0, 3))
def ddqn_train_chunk(config: DDQNConfig, env: ImaginationEnv, state: DDQNState, num_iterations: int,
                     dataset: Transition | None = None):
    """``num_iterations`` iterations in one ``lax.scan`` -> (state, mean metrics).

    ``dataset``: real (encoded offline) transitions, needed by ``config.conservative`` cql / combo.
    """
    state, m = jax.lax.scan(make_iteration(config, env, dataset), state, None, length=num_iterations)
    return state, jax.tree_util.tree_map(jnp.mean, m)


def ddqn_train(config: DDQNConfig, env: ImaginationEnv, key: jax.Array, workdir: Path | None = None,
               progress: bool = True, dataset: Transition | None = None, ckpt_interval_s: float = 120.0,
               progress_fn=None) -> tuple[DDQNState, list[dict], float]:
    """Full training (resumable in ``workdir``) -> (state, per-chunk metrics, seconds).

    ``dataset``: real transitions for ``config.conservative`` cql (the only data) / combo (mixed in).
    """
    make_batch_fn(config, dataset)  # fail early on a missing dataset
    ups = config.updates_per_step
    chunk = lambda s, n: ddqn_train_chunk(config, env, s, max(1, n // ups), dataset)
    return run_training(lambda: ddqn_init(config, env, key), chunk, config.num_updates,
                        config.chunk_updates, workdir, progress, desc="ddqn",
                        ckpt_interval_s=ckpt_interval_s, progress_fn=progress_fn)


def value(params, config: DDQNConfig, num_actions: int, obs) -> jax.Array:
    """V(z) = max_a Q(z, a): (B, F) -> (B,)."""
    return jnp.max(q_values(params, config, num_actions, obs), axis=-1)


def safe_action(params, config: DDQNConfig, num_actions: int, obs) -> jax.Array:
    """pi_safe(z) = argmax_a Q(z, a): (B, F) -> (B,) int32."""
    return jnp.argmax(q_values(params, config, num_actions, obs), axis=-1).astype(jnp.int32)


__all__ = ["DDQNConfig", "PRESETS", "DDQNState", "ddqn_init", "ddqn_train_chunk", "ddqn_train", "q_values",
           "value", "safe_action", "td_loss", "epsilon", "make_iteration"]
