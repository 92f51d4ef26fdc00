"""The Dubins car's constants and failure names, and the argument checks shared by the dynamics
(:mod:`unisafe_jax.envs.dubins`, which re-exports all of them) and the renderer
(:mod:`unisafe_jax.envs.dubins_render`): both import them from here, neither from the other.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

TWO_PI = 2.0 * math.pi
FAILURES = ("obstacle", "bands", "obstacle_rect")


@dataclasses.dataclass(frozen=True)
class DubinsConfig:
    """Physical constants and failure geometry (hashable: usable as a jit static argument)."""

    v: float = 1.0                 # speed (m/s)
    dt: float = 0.05               # time step (s)
    u_max: float = 1.25            # turn-rate bound (rad/s)
    box: float = 1.0               # bounding box |x|, |y| <= box; trajectories stop outside it
    view: float = 1.1              # rendered square [-view, view]^2 (also the GT grid extent)
    obstacle_radius: float = 0.5   # grey disc at the origin
    band_y: float = 0.6            # OOD-only failure |y| > band_y
    rect_min: tuple[float, float] = (0.6, -0.35)   # purple rectangle (obstacle_rect), lower-left
    rect_max: tuple[float, float] = (0.9, 0.35)    # upper-right

    def __post_init__(self):
        if not (self.v > 0 and self.dt > 0 and self.u_max > 0):
            raise ValueError(f"DubinsConfig: v, dt, u_max must be > 0, got {self.v}, {self.dt}, {self.u_max}")
        if not (self.box > 0 and self.view > 0 and self.obstacle_radius > 0 and self.band_y > 0):
            raise ValueError("DubinsConfig: box, view, obstacle_radius and band_y must be > 0")
        if not (self.rect_min[0] < self.rect_max[0] and self.rect_min[1] < self.rect_max[1]):
            raise ValueError(f"DubinsConfig: empty rectangle {self.rect_min}..{self.rect_max}")


def _check_state(state: jax.Array) -> jax.Array:
    state = jnp.asarray(state)
    if state.ndim < 1 or state.shape[-1] != 3:
        raise ValueError(f"Dubins state must have shape (..., 3) = (x, y, theta), got {state.shape}")
    if not jnp.issubdtype(state.dtype, jnp.floating):
        state = state.astype(jnp.float32)
    return state


def check_failure(failure: str) -> str:
    """Return ``failure`` or raise ``ValueError`` listing the choices."""
    if failure not in FAILURES:
        raise ValueError(f"unknown failure {failure!r}; choose one of {list(FAILURES)}")
    return failure
