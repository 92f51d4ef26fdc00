"""Dubins car: discrete-time dynamics, failure margins and the bounding box (pure JAX).

State ``s = (x, y, theta)`` with shape ``(..., 3)``; ``theta`` lives in ``[0, 2*pi)``.
Dynamics (the paper's, explicit Euler with the *current* heading)::

    x' = x + v*dt*cos(theta),  y' = y + v*dt*sin(theta),  theta' = (theta + dt*u) mod 2*pi

with ``v = 1``, ``dt = 0.05`` and ``u`` either one of ``DISCRETE_ACTIONS = {-1.25, 0, 1.25}``
(:func:`step_discrete`) or continuous in ``[-u_max, u_max]`` (:func:`step`, clipped).

Failure specifications (:func:`margin_fn`, signed distance, ``< 0`` = failure):

    "obstacle"       disc of radius 0.5 at the origin            l = |p| - 0.5
    "bands"          the OOD-only bands |y| > 0.6                 l = 0.6 - |y|
    "obstacle_rect"  the disc or the rectangle ``rect_min..rect_max``  l = min(disc, rect)

The rectangle of the two-failure example (paper Fig. 2: grey disc + purple rectangle) is chosen
here as ``[0.6, 0.9] x [-0.35, 0.35]``: right of the disc, inside the box, leaving a 0.1 m corridor
to the disc and 0.1 m to the wall, so it changes the reachable set without sealing the right side.

The renderer lives in :mod:`unisafe_jax.envs.dubins_render` and is re-exported here as
:func:`render`; :class:`DubinsConfig`, the failure names and the argument checks that both use live
in :mod:`unisafe_jax.envs.dubins_config` (re-exported here).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.envs.dubins_config import FAILURES, TWO_PI, DubinsConfig, _check_state, check_failure

DISCRETE_ACTIONS = jnp.array([-1.25, 0.0, 1.25], dtype=jnp.float32)


def wrap_angle(theta: jax.Array) -> jax.Array:
    """``theta mod 2*pi`` in ``[0, 2*pi)`` (also guards the float round-up to exactly 2*pi)."""
    t = jnp.mod(theta, TWO_PI)
    return jnp.where(t >= TWO_PI, t - TWO_PI, t)


def step(state: jax.Array, u: jax.Array, config: DubinsConfig = DubinsConfig()) -> jax.Array:
    """One step with continuous turn rate ``u`` (clipped to ``[-u_max, u_max]``).

    state (..., 3), u (...) broadcastable to state[..., 0]  ->  next state (..., 3).
    """
    state = _check_state(state)
    u = jnp.clip(jnp.asarray(u, state.dtype), -config.u_max, config.u_max)
    x, y, th = state[..., 0], state[..., 1], state[..., 2]
    d = config.v * config.dt
    nx = x + d * jnp.cos(th)
    ny = y + d * jnp.sin(th)
    nth = wrap_angle(th + config.dt * u)
    nx, ny, nth = jnp.broadcast_arrays(nx, ny, nth)
    return jnp.stack([nx, ny, nth], axis=-1)


def step_discrete(state: jax.Array, a_idx: jax.Array, config: DubinsConfig = DubinsConfig(),
                  actions: jax.Array = DISCRETE_ACTIONS) -> jax.Array:
    """One step with integer action index ``a_idx`` (...) into ``actions`` (default {-1.25, 0, 1.25})."""
    a_idx = jnp.asarray(a_idx)
    if not jnp.issubdtype(a_idx.dtype, jnp.integer):
        raise ValueError(f"step_discrete: a_idx must be an integer index, got dtype {a_idx.dtype}")
    actions = jnp.asarray(actions)
    if not isinstance(a_idx, jax.core.Tracer):   # host values are checked; under jit an index is clamped
        bad = np.asarray((a_idx < 0) | (a_idx >= actions.shape[0]))
        if bad.any():
            raise ValueError(f"step_discrete: a_idx must lie in [0, {actions.shape[0]}), got "
                             f"{np.asarray(a_idx)[bad][:5].tolist()}")
    return step(state, actions[a_idx], config)


def in_box(state: jax.Array, config: DubinsConfig = DubinsConfig()) -> jax.Array:
    """(...,3) -> (...) bool, True when ``|x| <= box`` and ``|y| <= box``."""
    state = _check_state(state)
    return (jnp.abs(state[..., 0]) <= config.box) & (jnp.abs(state[..., 1]) <= config.box)


def _disc_margin(config: DubinsConfig):
    def f(state):
        state = _check_state(state)
        return jnp.hypot(state[..., 0], state[..., 1]) - config.obstacle_radius
    return f


def _band_margin(config: DubinsConfig):
    def f(state):
        state = _check_state(state)
        return config.band_y - jnp.abs(state[..., 1])
    return f


def _rect_sdf(config: DubinsConfig):
    cx = 0.5 * (config.rect_min[0] + config.rect_max[0])
    cy = 0.5 * (config.rect_min[1] + config.rect_max[1])
    hx = 0.5 * (config.rect_max[0] - config.rect_min[0])
    hy = 0.5 * (config.rect_max[1] - config.rect_min[1])

    def f(state):
        state = _check_state(state)
        qx = jnp.abs(state[..., 0] - cx) - hx
        qy = jnp.abs(state[..., 1] - cy) - hy
        outside = jnp.hypot(jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0))
        inside = jnp.minimum(jnp.maximum(qx, qy), 0.0)
        return outside + inside
    return f


def margin_fn(failure: str, config: DubinsConfig = DubinsConfig()) -> Callable[[jax.Array], jax.Array]:
    """Signed-distance failure margin ``l(s)``: (..., 3) -> (...), ``l < 0`` inside the failure set."""
    if failure == "obstacle":
        return _disc_margin(config)
    if failure == "bands":
        return _band_margin(config)
    if failure == "obstacle_rect":
        disc, rect = _disc_margin(config), _rect_sdf(config)
        return lambda s: jnp.minimum(disc(s), rect(s))
    raise ValueError(f"unknown failure {failure!r}; choose one of {list(FAILURES)}")


def render(states, size: int = 128, failure: str = "obstacle", config: DubinsConfig = DubinsConfig()):
    """Batched RGB renderer (see :func:`unisafe_jax.envs.dubins_render.render`).

    states (..., 3) -> uint8 (..., size, size, 3).
    """
    from unisafe_jax.envs.dubins_render import render as _render

    return _render(states, size=size, failure=failure, config=config)

__all__ = ["DubinsConfig", "DISCRETE_ACTIONS", "FAILURES", "TWO_PI", "step", "step_discrete",
           "wrap_angle", "in_box", "margin_fn", "check_failure", "render"]
