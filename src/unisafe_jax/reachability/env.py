"""The abstract "imagination environment" every solver trains on (world-model agnostic).

An :class:`ImaginationEnv` is a pytree: ``params`` (traced: world-model weights, datasets of reset
latents, ...) plus static pure functions. The same DDQN / SAC code therefore runs on

* the privileged Dubins state (:mod:`unisafe_jax.reachability.privileged`), and
* world-model latents with an uncertainty function (:mod:`unisafe_jax.reachability.imagination`).

Contract of the raw functions (B = number of parallel rollouts, F = feature size)::

    reset_fn(params, key, batch)               -> inner state (pytree, leading axis B)
    obs_fn(params, inner)                      -> (B, F) value-network input
    step_fn(params, inner, action, key)        -> (inner', margin (B,), terminal (B,) bool, info dict)

``margin`` is the (augmented) margin l~ of the NEXT state; ``terminal`` marks true episode ends
(the Bellman target is then ``l'``). :meth:`ImaginationEnv.step` adds a fixed horizon: ``done =
terminal | t+1 == horizon`` and every done rollout is reset in the same call (auto-reset), so a
``lax.scan`` over steps never stops. ``time_limit`` says what the horizon is (issue 30):

    "terminal" (default)  the imagined episode ENDS at its horizon: the last step is terminal, its
                          target the margin alone (the authors' ``done`` at the last step). The value
                          is then a reach value over at most ``horizon`` steps, one that an ID rollout's
                          few transitions above eps_hat do not drive below delta (DESIGN §6).
    "bootstrap"           the old behaviour: a time limit that is ``done`` but not ``terminal`` (the
                          target bootstraps), so the value is the infinite-horizon reach value.
Actions: int32 indices (B,) when ``num_actions`` is set (discrete), else float (B, action_dim) in
[-1, 1] (continuous; the env scales them).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

TIME_LIMITS = ("terminal", "bootstrap")


@struct.dataclass
class Transition:
    obs: jax.Array        # (B, F)
    action: jax.Array     # (B,) int32 or (B, A) float32
    margin: jax.Array     # (B,) margin of the next state
    next_obs: jax.Array   # (B, F)
    terminal: jax.Array   # (B,) bool: Bellman target = margin
    done: jax.Array       # (B,) bool: the rollout ended here (terminal or time limit) and was reset


@struct.dataclass
class EnvState:
    inner: Any            # env-specific pytree, leading axis B
    obs: jax.Array        # (B, F) observation of ``inner``
    t: jax.Array          # (B,) int32 steps since the last reset


@struct.dataclass
class ImaginationEnv:
    params: Any
    reset_fn: Callable = struct.field(pytree_node=False)
    obs_fn: Callable = struct.field(pytree_node=False)
    step_fn: Callable = struct.field(pytree_node=False)
    obs_dim: int = struct.field(pytree_node=False)
    horizon: int = struct.field(pytree_node=False)
    num_actions: int | None = struct.field(pytree_node=False, default=None)
    action_dim: int | None = struct.field(pytree_node=False, default=None)
    time_limit: str = struct.field(pytree_node=False, default="terminal")   # "terminal" | "bootstrap"

    def __post_init__(self):
        if self.time_limit not in TIME_LIMITS:
            raise ValueError(f"ImaginationEnv.time_limit must be one of {TIME_LIMITS}, got {self.time_limit!r}")

    @property
    def discrete(self) -> bool:
        return self.num_actions is not None

    def reset(self, key: jax.Array, batch: int) -> EnvState:
        inner = self.reset_fn(self.params, key, batch)
        obs = self.obs_fn(self.params, inner)
        return EnvState(inner=inner, obs=obs, t=jnp.zeros((batch,), jnp.int32))

    def step(self, state: EnvState, action: jax.Array, key: jax.Array) -> tuple[EnvState, Transition]:
        """One imagined step of every rollout, then auto-reset of the finished ones."""
        b = state.obs.shape[0]
        k_step, k_reset = jax.random.split(key)
        inner, margin, terminal, _ = self.step_fn(self.params, state.inner, action, k_step)
        next_obs = self.obs_fn(self.params, inner)
        t = state.t + 1
        limit = t >= self.horizon
        done = terminal | limit
        if self.time_limit == "terminal":
            terminal = terminal | limit
        fresh = self.reset(k_reset, b)
        sel = lambda new, old: jnp.where(done.reshape((b,) + (1,) * (new.ndim - 1)), new, old)
        new_state = EnvState(inner=jax.tree_util.tree_map(sel, fresh.inner, inner),
                             obs=sel(fresh.obs, next_obs), t=jnp.where(done, 0, t))
        tr = Transition(obs=state.obs, action=action, margin=margin, next_obs=next_obs,
                        terminal=terminal, done=done)
        return new_state, tr


def transition_example(env: ImaginationEnv) -> Transition:
    """One row (no batch axis) of the env's transitions, for :func:`replay.replay_init`."""
    f = jnp.zeros((env.obs_dim,), jnp.float32)
    a = jnp.zeros((), jnp.int32) if env.discrete else jnp.zeros((env.action_dim,), jnp.float32)
    return Transition(obs=f, action=a, margin=jnp.zeros((), jnp.float32), next_obs=f,
                      terminal=jnp.zeros((), bool), done=jnp.zeros((), bool))


__all__ = ["TIME_LIMITS", "Transition", "EnvState", "ImaginationEnv", "transition_example"]
