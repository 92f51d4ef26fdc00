"""Privileged "imagination": the true Dubins car as an :class:`ImaginationEnv` (solver check).

State (B, 3) = (x, y, theta); value-network input ``features(state) = (x, y, cos theta, sin theta)``.
Margin = the signed-distance failure margin of the next state (``envs.dubins.margin_fn``).
Leaving the square |x| or |y| > ``exit_bound`` ends the rollout as a TERMINAL transition (target
``l' > 0`` there: driving out is safe). Default ``exit_bound = config.view`` (1.1) matches the grid
ground truth (``groundtruth.grid``): it has no box, it clamps successors to the grid edge
[-view, view]^2, and every edge state is safe (>= 0.6 m from the disc), so "leaving the grid is
safe" there too. ``exit_bound = config.box`` (1.0) is the authors' data/episode rule instead.
Rollouts restart uniformly in ``[-reset_extent, reset_extent]^2 x [0, 2 pi)`` (default: the
ground-truth extent ``view``, so every evaluated state is visited).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from unisafe_jax.envs import dubins
from unisafe_jax.reachability.env import ImaginationEnv


def features(state: jax.Array) -> jax.Array:
    """(..., 3) -> (..., 4) = (x, y, cos theta, sin theta)."""
    return jnp.stack([state[..., 0], state[..., 1], jnp.cos(state[..., 2]), jnp.sin(state[..., 2])], -1)


def dubins_env(failure: str = "obstacle", config: dubins.DubinsConfig = dubins.DubinsConfig(),
               discrete: bool = True, horizon: int = 20, reset_extent: float | None = None,
               exit_bound: float | None = None, time_limit: str = "bootstrap") -> ImaginationEnv:
    """Privileged Dubins env. discrete: actions index ``DISCRETE_ACTIONS``; else a (B, 1) action in
    [-1, 1] scaled by ``u_max``. time_limit: ``env.TIME_LIMITS`` (the solver check keeps the
    bootstrapped time limit: the true car's value is compared with the grid's)."""
    dubins.check_failure(failure)
    margin = dubins.margin_fn(failure, config)
    extent = config.view if reset_extent is None else float(reset_extent)
    bound = config.view if exit_bound is None else float(exit_bound)

    def reset_fn(params, key, batch):
        kx, kt = jax.random.split(key)
        xy = jax.random.uniform(kx, (batch, 2), minval=-extent, maxval=extent)
        th = jax.random.uniform(kt, (batch, 1), minval=0.0, maxval=dubins.TWO_PI)
        return jnp.concatenate([xy, th], -1)

    def obs_fn(params, state):
        return features(state)

    def step_fn(params, state, action, key):
        if discrete:
            nxt = dubins.step_discrete(state, action, config)
        else:
            nxt = dubins.step(state, action[..., 0] * config.u_max, config)
        terminal = (jnp.abs(nxt[..., 0]) > bound) | (jnp.abs(nxt[..., 1]) > bound)
        return nxt, margin(nxt), terminal, {}

    return ImaginationEnv(params=(), reset_fn=reset_fn, obs_fn=obs_fn, step_fn=step_fn, obs_dim=4,
                          horizon=horizon, time_limit=time_limit, num_actions=len(dubins.DISCRETE_ACTIONS) if discrete else None,
                          action_dim=None if discrete else 1)


__all__ = ["features", "dubins_env"]
