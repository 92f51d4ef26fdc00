"""Soft Actor-Critic for the discounted safety Bellman equation (continuous actions), in imagination.

Paper settings (``paper`` preset): actor and critics 4 x 512 LayerNorm ReLU, AdamW 1e-4 for both,
gamma 0.85 -> goal 0.9999 on the authors' step schedule (0.988 after 200k updates), batch 512, 30-step imagination, one update per imagined step
(200k updates, buffer 500k in the table). Two critics with **separate** parameters: one
:class:`~networks.Critic` module whose parameters are stacked along a leading axis of size 2 and
vmapped -- two independent trunks, initialised with different keys (the authors' code shares one
trunk; we do not).

Critic target: ``V' = min_i Q_targ_i(z', a')`` with ``a' = pi_safe(z') = max_action tanh(mean(z'))``,
the deterministic action the filter executes -- the paper's safety target
``y = (1 - gamma) l' + gamma min(l', max_a' Q(z', a'))`` with the actor standing in for the max --
``y = safety_target(l', V', gamma_t, terminal)``; loss = sum_i mean (Q_i(z, a) - y)^2.
**Why the mean and not a sample** (``target_action``, issue 30): standard SAC bootstraps on
``a' ~ pi(.|z')``, i.e. learns the value of the *exploring* policy. Where the data's actions occupy a
narrow band of the action box (the block task's scripted controller: median |a| 0.006, 90 % within
0.02-0.3 per dimension, against a policy noise the entropy target keeps near -1 nat per dimension),
that noise alone takes imagined transitions above eps_hat, so the critic learns a value far below
the fallback's own: measured on the block quick model, imagined 30-step rollouts of the sampled
policy from held-out ID posteriors cross eps_hat in 79-100 % of starts (discounted-min value
-0.11 / -0.20) while the deterministic fallback's never do (0.72 / 0.53), and the trained critic
reads -0.02 / -0.04 there -- the noisy policy's value, below delta, so UNISafe halts every episode.
``"sample"`` (standard SAC) stays an option and is the return target's default (LOMPO). The
soft-value backup ``V' - alpha log pi(a'|z')`` of standard SAC is opt-in (``entropy_in_target``):
its entropy bonus is not a safety margin and biases V upwards, off the paper's fixed point.
Actor: minimise ``alpha * log pi(a|z) - min_i Q_i(z, a)`` (reparameterised, tanh-squashed Gaussian
via distrax). Entropy coefficient: auto-tuned by default (``log_alpha`` trained so that the
policy entropy tracks ``target_entropy = -action_dim``); ``auto_alpha=False`` keeps ``init_alpha``.
Gamma schedule (``gamma_schedule``, issue 30): ``"step"`` (default) is the authors'
``StepLRMargin(0.85, period=4e3, goal=0.9999, decay=0.95)``: ``1 - gamma`` starts at
``1 - gamma_start`` and is multiplied by ``gamma_decay`` every ``gamma_period`` updates, never beyond
the goal ``gamma_end``, i.e. ``gamma_k = min(gamma_end, 1 - (1 - gamma_start) decay^floor(k / period))``
-- 0.988 after the paper's 200k updates (50 periods), so with the terminal imagination horizon the
value tolerates an i.i.d. exceedance rate of ~2.4 % (``evaluation.exceedance``). ``gamma_period``
None scales the period with the budget, ``num_updates / 50`` (the authors' 200k / 4k), so every
preset ends at the same gamma as the paper's run (quick SAC 10k updates: period 200; the block
pipeline's 3000: 60). ``"loglinear"``: the old schedule, ``1 - gamma_t`` decays log-linearly from
``1 - gamma_start`` to ``1 - gamma_end`` over the first ``gamma_anneal_fraction`` of the updates,
then stays at ``gamma_end`` (0.9999).
Action bound: the actor's action is ``max_action * tanh(.)`` (the authors' block SAC: 0.5); the
buffer, the critics and ``safe_action`` all use that scaled action (the log-probability stays the
tanh-squashed Gaussian's: a constant shift that the entropy target absorbs).
``target="return"`` swaps the safety target for the ordinary return ``y = r + gamma V'`` (the
env's ``margin`` field then carries a reward): task-policy learning in imagination, the LOMPO
baseline of :mod:`unisafe_jax.offline_rl`; the safety filter never sets it.
Outputs: ``Q(z, a)`` (min of the twins), ``pi_safe(z) = tanh(mean(z))``, ``V(z) = Q(z, pi_safe(z))``.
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

from unisafe_jax.reachability.bellman import return_target, safety_target
from unisafe_jax.reachability.conservative import (
    CONSERVATIVE,
    combo_penalty_continuous,
    cql_penalty_continuous,
    split_batch,
)
from unisafe_jax.reachability.env import EnvState, ImaginationEnv, Transition, transition_example
from unisafe_jax.reachability.networks import Actor, Critic, sample_action
from unisafe_jax.reachability.replay import ReplayState, make_batch_fn, replay_add, replay_init
from unisafe_jax.reachability.training import run_training
from unisafe_jax.sharding import constrain_batch


GAMMA_SCHEDULES = ("step", "loglinear")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    actor_hidden: tuple[int, ...] = (512, 512, 512, 512)
    critic_hidden: tuple[int, ...] = (512, 512, 512, 512)
    layer_norm: bool = True
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    alpha_lr: float = 1e-4
    weight_decay: float = 1e-2
    max_grad_norm: float = 10.0
    gamma_start: float = 0.85
    gamma_end: float = 0.9999
    gamma_anneal_fraction: float = 0.5       # "loglinear" only
    gamma_schedule: str = "step"              # "step" (the authors' StepLRMargin) | "loglinear" (old)
    gamma_period: int | None = None           # "step": updates per decay (None: num_updates / 50)
    gamma_decay: float = 0.95                 # "step": factor on 1 - gamma per period
    max_action: float = 1.0                   # actions are max_action * tanh(.) (blocks: 0.5)
    batch_size: int = 512
    num_updates: int = 200_000
    buffer_size: int = 500_000
    num_envs: int = 256
    tau: float = 0.005
    auto_alpha: bool = True
    init_alpha: float = 0.1
    target_entropy: float | None = None      # None: -action_dim
    entropy_in_target: bool = False          # True: standard SAC soft-value backup (off the paper's target)
    chunk_updates: int = 1000
    conservative: str = "none"               # "cql" | "combo" (conservative.py)
    cql_alpha: float = 1.0                   # weight of the CQL / COMBO penalty
    combo_real_ratio: float = 0.5            # COMBO: fraction of each batch drawn from the dataset
    cql_num_actions: int = 10                # uniform actions for the log-integral estimate
    target: str = "safety"                   # "safety" (the paper's) | "return" (r + gamma V', task policies)
    target_action: str | None = None         # the next action a' of the critic target: "mean" (pi_safe(z'), the
                                             # executed fallback) | "sample" (a' ~ pi, standard SAC); None: "mean" for
                                             # the safety target, "sample" for the return target (module docstring)

    def __post_init__(self):
        if self.target not in ("safety", "return"):
            raise ValueError(f"SACConfig.target must be 'safety' or 'return', got {self.target!r}")
        for g in (self.gamma_start, self.gamma_end):
            if not 0.0 <= g < 1.0 + 1e-12:
                raise ValueError(f"gamma must be in [0, 1], got {g}")
        if self.gamma_schedule not in GAMMA_SCHEDULES:
            raise ValueError(f"gamma_schedule must be one of {GAMMA_SCHEDULES}, got {self.gamma_schedule!r}")
        if self.gamma_period is not None and self.gamma_period < 1:
            raise ValueError(f"gamma_period must be >= 1 (or None), got {self.gamma_period}")
        if not 0.0 < self.gamma_decay <= 1.0:
            raise ValueError(f"gamma_decay must be in (0, 1], got {self.gamma_decay}")
        if not self.max_action > 0:
            raise ValueError(f"max_action must be > 0, got {self.max_action}")
        if min(self.batch_size, self.num_updates, self.buffer_size, self.num_envs) < 1:
            raise ValueError("SACConfig sizes must be >= 1")
        if self.init_alpha <= 0:
            raise ValueError(f"init_alpha must be > 0, got {self.init_alpha}")
        if self.conservative not in CONSERVATIVE:
            raise ValueError(f"conservative must be one of {CONSERVATIVE}, got {self.conservative!r}")
        if self.conservative == "combo":
            split_batch(self.batch_size, self.combo_real_ratio)
        if self.target_action not in (None, "mean", "sample"):
            raise ValueError(f"target_action must be 'mean', 'sample' or None, got {self.target_action!r}")
        if self.target_action == "mean" and self.entropy_in_target:
            raise ValueError("entropy_in_target needs target_action='sample' (the soft value's log pi is of a "
                             "sampled next action, not of pi_safe)")


PRESETS = {
    "smoke": SACConfig(actor_hidden=(64, 64), critic_hidden=(64, 64), batch_size=64, num_updates=200,
                       buffer_size=5_000, num_envs=32, chunk_updates=100, actor_lr=1e-3, critic_lr=1e-3,
                       alpha_lr=1e-3),
    "quick": SACConfig(actor_hidden=(256, 256), critic_hidden=(256, 256), batch_size=256, num_updates=10_000,
                       buffer_size=100_000, num_envs=64, chunk_updates=2_000, actor_lr=3e-4, critic_lr=3e-4,
                       alpha_lr=3e-4),
    "paper": SACConfig(),
}


@struct.dataclass
class SACState:
    actor_params: Any
    critic_params: Any          # leaves (2, ...): two separate critics
    target_critic_params: Any
    log_alpha: jax.Array        # ()
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    replay: ReplayState
    env_state: EnvState
    key: jax.Array
    updates: jax.Array          # () int32


def _actor(config, env):
    if env.discrete:
        raise ValueError("SAC needs a continuous-action env (env.action_dim set)")
    return Actor(hidden=tuple(config.actor_hidden), action_dim=env.action_dim, layer_norm=config.layer_norm)


def _critic(config):
    return Critic(hidden=tuple(config.critic_hidden), layer_norm=config.layer_norm)


def _tx(config, lr):
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                       optax.adamw(lr, weight_decay=config.weight_decay))


def gamma_period(config: SACConfig) -> int:
    """Updates per decay of the "step" schedule (``gamma_period``, or ``num_updates / 50``)."""
    return int(config.gamma_period) if config.gamma_period is not None else max(1, round(config.num_updates / 50))


def gamma_schedule(config: SACConfig, updates) -> jax.Array:
    """gamma after ``updates`` updates (module docstring; ``config.gamma_schedule``)."""
    if config.gamma_schedule == "step":
        k = jnp.floor(jnp.asarray(updates, jnp.float32) / gamma_period(config))
        g = 1.0 - (1.0 - config.gamma_start) * jnp.power(jnp.float32(config.gamma_decay), k)
        return jnp.minimum(g, config.gamma_end)
    frac = jnp.clip(updates / max(1.0, config.gamma_anneal_fraction * config.num_updates), 0.0, 1.0)
    log1m = (1 - frac) * jnp.log(1.0 - config.gamma_start) + frac * jnp.log(1.0 - config.gamma_end)
    return 1.0 - jnp.exp(log1m)


def twin_q(critic_params, config: SACConfig, obs, action) -> jax.Array:
    """Both critics: (B, F), (B, A) -> (2, B)."""
    crit = _critic(config)
    return jax.vmap(lambda p: crit.apply({"params": p}, obs, action))(critic_params)


def policy_params(actor_params, config, env, obs):
    return _actor(config, env).apply({"params": actor_params}, obs)


def safe_action(actor_params, config: SACConfig, env: ImaginationEnv, obs) -> jax.Array:
    """Deterministic fallback pi_safe(z) = max_action tanh(mean): (B, F) -> (B, A) in (-max_action, max_action)."""
    mean, _ = policy_params(actor_params, config, env, obs)
    return config.max_action * jnp.tanh(mean)


def target_action(config: SACConfig) -> str:
    """The critic target's next action: ``config.target_action``, or by default ``"mean"`` for the
    safety target and ``"sample"`` for the return target or a soft-value backup (``entropy_in_target``:
    its ``- alpha log pi(a'|z')`` is the sampled action's)."""
    if config.target_action is not None:
        return config.target_action
    return "sample" if config.target == "return" or config.entropy_in_target else "mean"


def _sample(config: SACConfig, mean, log_std, key):
    a, logp = sample_action(mean, log_std, key)
    return config.max_action * a, logp


def q_value(critic_params, config: SACConfig, obs, action) -> jax.Array:
    """Q(z, a) = min over the twin critics: (B,)."""
    return jnp.min(twin_q(critic_params, config, obs, action), axis=0)


def value(actor_params, critic_params, config: SACConfig, env: ImaginationEnv, obs) -> jax.Array:
    """V(z) = Q(z, pi_safe(z)): (B,)."""
    return q_value(critic_params, config, obs, safe_action(actor_params, config, env, obs))


def sac_init(config: SACConfig, env: ImaginationEnv, key: jax.Array) -> SACState:
    return _init_jit(config, env, key)


@partial(jax.jit, static_argnums=0)
def _init_jit(config, env, key):
    k_a, k_c, k_env, k_fill, key = jax.random.split(key, 5)
    obs0 = jnp.zeros((1, env.obs_dim), jnp.float32)
    act0 = jnp.zeros((1, env.action_dim), jnp.float32)
    actor_params = _actor(config, env).init(k_a, obs0)["params"]
    critic_params = jax.vmap(lambda k: _critic(config).init(k, obs0, act0)["params"])(jax.random.split(k_c, 2))
    log_alpha = jnp.log(jnp.asarray(config.init_alpha, jnp.float32))
    replay = replay_init(transition_example(env), config.buffer_size)
    env_state = env.reset(k_env, config.num_envs)
    n_fill = max(1, -(-min(config.buffer_size, 4 * config.batch_size) // config.num_envs))

    def fill(carry, k):
        env_state, replay = carry
        k_a, k_s = jax.random.split(k)
        a = jax.random.uniform(k_a, (config.num_envs, env.action_dim), minval=-config.max_action,
                               maxval=config.max_action)
        env_state, tr = env.step(env_state, a, k_s)
        return (env_state, replay_add(replay, tr)), None

    (env_state, replay), _ = jax.lax.scan(fill, (env_state, replay), jax.random.split(k_fill, n_fill))
    return SACState(actor_params=actor_params, critic_params=critic_params, target_critic_params=critic_params,
                    log_alpha=log_alpha, actor_opt=_tx(config, config.actor_lr).init(actor_params),
                    critic_opt=_tx(config, config.critic_lr).init(critic_params),
                    alpha_opt=optax.adam(config.alpha_lr).init(log_alpha), replay=replay, env_state=env_state,
                    key=key, updates=jnp.zeros((), jnp.int32))


def critic_loss(config, env, critic_params, target_critic_params, actor_params, alpha, batch: Transition,
                gamma, key, n_real: int | None = None):
    mean, log_std = policy_params(actor_params, config, env, batch.next_obs)
    if target_action(config) == "mean":
        a_next, logp_next = config.max_action * jnp.tanh(mean), None
    else:
        a_next, logp_next = _sample(config, mean, log_std, key)
    q_next = jnp.min(twin_q(target_critic_params, config, batch.next_obs, a_next), axis=0)
    v_next = q_next - alpha * logp_next if config.entropy_in_target else q_next
    bellman = return_target if config.target == "return" else safety_target
    y = jax.lax.stop_gradient(bellman(batch.margin, v_next, gamma, batch.terminal))
    q = twin_q(critic_params, config, batch.obs, batch.action)
    loss = jnp.sum(jnp.mean((q - y[None]) ** 2, axis=1))
    aux = {"q_mean": jnp.mean(q), "target_mean": jnp.mean(y)}
    if config.conservative != "none":
        k_u = jax.random.fold_in(key, 1)
        b, a_dim = batch.action.shape
        a_u = jax.random.uniform(k_u, (config.cql_num_actions, b, a_dim), minval=-config.max_action,
                                 maxval=config.max_action)
        q_u = jax.vmap(lambda a: twin_q(critic_params, config, batch.obs, a))(a_u)       # (N, 2, B)
        if config.conservative == "cql":
            pen = sum(cql_penalty_continuous(q_u[:, i], q[i], a_dim) for i in range(2))
        else:  # combo: down on the imagined rows, up on the dataset rows (the first n_real)
            pen = sum(combo_penalty_continuous(q_u[:, i, n_real:], q[i, :n_real], a_dim) for i in range(2))
        loss = loss + config.cql_alpha * pen
        aux["conservative"] = pen
    return loss, aux


def actor_loss(config, env, actor_params, critic_params, alpha, obs, key):
    mean, log_std = policy_params(actor_params, config, env, obs)
    a, logp = _sample(config, mean, log_std, key)
    q = jnp.min(twin_q(critic_params, config, obs, a), axis=0)
    return jnp.mean(alpha * logp - q), logp


def make_iteration(config: SACConfig, env: ImaginationEnv, dataset: Transition | None = None):
    """Scan body: one imagined step of all rollouts (stochastic actor) + one SAC update.

    ``config.conservative``: "cql" trains on ``dataset`` only (no imagination), "combo" mixes it
    into every batch (conservative.py).
    """
    tx_a, tx_c, tx_al = _tx(config, config.actor_lr), _tx(config, config.critic_lr), optax.adam(config.alpha_lr)
    target_entropy = -float(env.action_dim) if config.target_entropy is None else config.target_entropy

    batch_fn = make_batch_fn(config, dataset)
    collect = config.conservative != "cql"

    def iteration(state: SACState, _):
        key, k_act, k_env, k_s, k_c, k_a = jax.random.split(state.key, 6)
        env_state, replay = state.env_state, state.replay
        if collect:
            mean, log_std = policy_params(state.actor_params, config, env, state.env_state.obs)
            a, _ = _sample(config, mean, log_std, k_act)
            env_state, tr = env.step(state.env_state, a, k_env)
            env_state = constrain_batch(env_state)  # rollouts split over devices (sharding.data_parallel)
            replay = replay_add(state.replay, tr)
        batch, n_real = batch_fn(replay, k_s)
        batch = constrain_batch(batch)
        margin_mean = jnp.mean(tr.margin) if collect else jnp.mean(batch.margin)
        gamma = gamma_schedule(config, state.updates)
        alpha = jnp.exp(state.log_alpha)

        (c_loss, c_aux), g = jax.value_and_grad(critic_loss, argnums=2, has_aux=True)(
            config, env, state.critic_params, state.target_critic_params, state.actor_params, alpha, batch, gamma, k_c,
            n_real)
        upd, critic_opt = tx_c.update(g, state.critic_opt, state.critic_params)
        critic_params = optax.apply_updates(state.critic_params, upd)

        (a_loss, logp), g = jax.value_and_grad(actor_loss, argnums=2, has_aux=True)(
            config, env, state.actor_params, critic_params, alpha, batch.obs, k_a)
        upd, actor_opt = tx_a.update(g, state.actor_opt, state.actor_params)
        actor_params = optax.apply_updates(state.actor_params, upd)

        log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
        if config.auto_alpha:
            ent_gap = jax.lax.stop_gradient(jnp.mean(logp) + target_entropy)
            g = -ent_gap      # d/dlog_alpha of -log_alpha * (logp + target_entropy)
            upd, alpha_opt = tx_al.update(g, state.alpha_opt, state.log_alpha)
            log_alpha = optax.apply_updates(state.log_alpha, upd)

        target = optax.incremental_update(critic_params, state.target_critic_params, config.tau)
        m = {"critic_loss": c_loss, "actor_loss": a_loss, "alpha": alpha, "gamma": gamma,
             "entropy": -jnp.mean(logp), "margin_mean": margin_mean, **c_aux}
        new = SACState(actor_params=actor_params, critic_params=critic_params, target_critic_params=target,
                       log_alpha=log_alpha, actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt,
                       replay=replay, env_state=env_state, key=key, updates=state.updates + 1)
        return new, m

    return iteration


@partial(jax.jit, static_argnums=(0, 3))
def sac_train_chunk(config: SACConfig, env: ImaginationEnv, state: SACState, num_updates: int,
                    dataset: Transition | None = None):
    """``num_updates`` iterations in one ``lax.scan`` -> (state, mean metrics)."""
    state, m = jax.lax.scan(make_iteration(config, env, dataset), state, None, length=num_updates)
    return state, jax.tree_util.tree_map(jnp.mean, m)


def sac_train(config: SACConfig, env: ImaginationEnv, key: jax.Array, workdir: Path | None = None,
              progress: bool = True, dataset: Transition | None = None, ckpt_interval_s: float = 120.0,
              progress_fn=None) -> tuple[SACState, list[dict], float]:
    """Full training (resumable in ``workdir``) -> (state, per-chunk metrics, seconds)."""
    make_batch_fn(config, dataset)  # fail early on a missing dataset
    return run_training(lambda: sac_init(config, env, key),
                        lambda s, n: sac_train_chunk(config, env, s, n, dataset),
                        config.num_updates, config.chunk_updates, workdir, progress, desc="sac",
                        ckpt_interval_s=ckpt_interval_s, progress_fn=progress_fn)


__all__ = ["SACConfig", "PRESETS", "SACState", "sac_init", "sac_train_chunk", "sac_train", "twin_q", "q_value",
           "value", "safe_action", "gamma_schedule", "gamma_period", "GAMMA_SCHEDULES", "critic_loss", "actor_loss", "make_iteration"]
