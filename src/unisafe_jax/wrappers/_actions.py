"""How an environment's action and a filter's action meet (shared by the brax and gym wrappers).

Discrete filters (DDQN, the Dubins car) decide over action *indices*; environments take vectors.
The default mapping reads an environment action (n,) as scores (index = argmax) and hands the
environment the one-hot vector of the executed index; continuous filters (SAC) pass vectors through.
A HALT of a discrete filter (index -1) has no action of its own: the environment gets the filter's
safe action and the wrapper ends the episode (``halt_ends_episode``), as the paper's "stop operation".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def to_filter_action(discrete: bool, action: jax.Array) -> jax.Array:
    """Environment action (..., n) -> filter action: int index (...) (discrete) or float (..., n)."""
    a = jnp.asarray(action)
    if discrete:
        if jnp.issubdtype(a.dtype, jnp.integer):        # an index (of any rank: () or (1,))
            return jnp.reshape(a, ()).astype(jnp.int32)
        return jnp.argmax(a, axis=-1).astype(jnp.int32)
    return a.astype(jnp.float32)


def executed_index(a_exec: jax.Array, safe_action: jax.Array, halted: jax.Array) -> jax.Array:
    """A discrete filter's executed index: its decision, or the safe action where it HALTed (-1)."""
    return jnp.where(halted, safe_action, a_exec).astype(jnp.int32)


def one_hot_action(discrete: bool, a: jax.Array, action_size: int) -> jax.Array:
    """A filter action as the environment's vector (..., action_size): one-hot of an index, or ``a``."""
    if discrete:
        return jax.nn.one_hot(a, action_size, dtype=jnp.float32)
    return jnp.asarray(a).astype(jnp.float32)


def to_env_action(discrete: bool, a_exec: jax.Array, safe_action: jax.Array, halted: jax.Array,
                  action_size: int) -> jax.Array:
    """Filter's executed action -> environment action (..., action_size)."""
    if discrete:
        a_exec = executed_index(a_exec, safe_action, halted)
    return one_hot_action(discrete, a_exec, action_size)
