"""How an environment's action and a filter's action meet (shared by the brax and gym wrappers).

Discrete filters (DDQN, the Dubins car) decide over action *indices*; environments take vectors.
The default mapping reads an environment action (n,) as scores (index = argmax) and hands the
environment the one-hot vector of the executed index; continuous filters (SAC) pass vectors through.
A HALT of a discrete filter (:data:`~unisafe_jax.filter.HALT_ACTION`) has no action of its own: the
environment gets the filter's safe action and the wrapper ends the episode (``halt_ends_episode``), as
the paper's "stop operation". Scores that are not finite (a NaN from the policy) become
``HALT_ACTION``, which the filter treats as invalid input (HALT, ``invalid`` set, latent kept).

Both wrappers report the same ``info`` names (:data:`INFO_NAMES`): ``filter_`` + the filter's own
decision keys, and ``cost``: 1.0 where the filter overrode the task action (fallback or HALT), else
0.0 -- the wrapped environment's own ``cost``, if it has one, moves to ``env_cost``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

FLAGS = ("allowed", "intervened", "halted", "invalid")           # 0/1 per step (brax: also in state.metrics)
VALUES = ("q_task", "u_task", "u_safe", "value")                  # the filter's figures, -inf where not finite
INFO_NAMES = tuple(f"filter_{k}" for k in FLAGS + VALUES) + ("filter_task_action", "filter_action", "cost")


def to_filter_action(discrete: bool, action: jax.Array) -> jax.Array:
    """Environment action (..., n) -> filter action: int index (...) (discrete) or float (..., n)."""
    a = jnp.asarray(action)
    if discrete:
        from unisafe_jax.filter import HALT_ACTION

        if jnp.issubdtype(a.dtype, jnp.integer):        # an index (of any rank: () or (1,))
            return jnp.reshape(a, ()).astype(jnp.int32)
        ok = jnp.all(jnp.isfinite(a), axis=-1)          # NaN / inf scores: invalid input, not argmax = 0
        return jnp.where(ok, jnp.argmax(a, axis=-1), HALT_ACTION).astype(jnp.int32)
    return a.astype(jnp.float32)


def underlying_task(env) -> dict | None:
    """``{"env", "failure"}`` of a known environment under any wrappers (the Dubins brax / gymnasium
    envs), for :func:`unisafe_jax.saved_filter.check_task`; None for others."""
    seen = 0
    while env is not None and seen < 50:
        cfg = getattr(env, "config", None)
        if type(env).__name__ in ("DubinsEnv", "DubinsGymEnv") and hasattr(cfg, "failure"):
            return {"env": "dubins", "failure": cfg.failure}
        env = getattr(env, "env", None)
        seen += 1
    return None


def check_env_task(flt, env, task, who: str) -> None:
    """Refuse a filter whose manifest's task is not the environment's (``task``: ``{"env", "failure"}``
    given by the caller, else found under the wrappers; nothing to check when neither is known)."""
    task = task if task is not None else underlying_task(env)
    if task is not None and getattr(flt, "manifest", None) is not None:
        from unisafe_jax.saved_filter import check_task

        check_task(flt, task.get("env"), task.get("failure"), who)


def executed_index(a_exec: jax.Array, safe_action: jax.Array, halted: jax.Array) -> jax.Array:
    """A discrete filter's executed index: its decision, or the safe action where it HALTed (-1)."""
    return jnp.where(halted, safe_action, a_exec).astype(jnp.int32)


def one_hot_action(discrete: bool, a: jax.Array, action_size: int) -> jax.Array:
    """A filter action as the environment's vector (..., action_size): one-hot of an index (all zeros
    for HALT_ACTION), or ``a``."""
    if discrete:
        return jax.nn.one_hot(a, action_size, dtype=jnp.float32)
    return jnp.asarray(a).astype(jnp.float32)


def to_env_action(discrete: bool, a_exec: jax.Array, safe_action: jax.Array, halted: jax.Array,
                  action_size: int) -> jax.Array:
    """Filter's executed action -> environment action (..., action_size)."""
    if discrete:
        a_exec = executed_index(a_exec, safe_action, halted)
    return one_hot_action(discrete, a_exec, action_size)
