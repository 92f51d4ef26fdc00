"""Independent reference: the continuous-time Dubins avoid problem solved by hj_reachability.

``dx = v cos θ, dy = v sin θ, dθ = u,  |u| <= u_max`` (control maximises the value), backward
reachable tube of the failure set over ``horizon`` seconds (level-set method, WENO5 + TVD-RK3
by default), on the same axes as :func:`unisafe_jax.groundtruth.grid.make_axes`.
hj_reachability is a test/benchmark dependency only; it is imported when called.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np

from unisafe_jax.envs.dubins import DubinsConfig, TWO_PI, check_failure, margin_fn


def _dubins_dynamics(config: DubinsConfig):
    import hj_reachability as hj

    class Dubins(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self):
            super().__init__("max", "min",
                             hj.sets.Box(jnp.array([-config.u_max]), jnp.array([config.u_max])),
                             hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

        def open_loop_dynamics(self, state, time):
            return jnp.array([config.v * jnp.cos(state[2]), config.v * jnp.sin(state[2]), 0.0])

        def control_jacobian(self, state, time):
            return jnp.array([[0.0], [0.0], [1.0]])

        def disturbance_jacobian(self, state, time):
            return jnp.zeros((3, 1))

    return Dubins()


def hj_problem(failure: str, grid: Sequence[int], config: DubinsConfig = DubinsConfig(),
               accuracy: str = "very_high"):
    """(settings, dynamics, hj grid, initial values l) for ``hj.solve`` / ``hj.step``."""
    import hj_reachability as hj

    check_failure(failure)
    grid = tuple(int(g) for g in grid)
    hgrid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.array([-config.view, -config.view, 0.0]), np.array([config.view, config.view, TWO_PI])),
        grid, periodic_dims=2)
    l = margin_fn(failure, config)(hgrid.states)
    settings = hj.SolverSettings.with_accuracy(accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    return settings, _dubins_dynamics(config), hgrid, l


def solve_hj(failure: str, grid: Sequence[int] = (51, 51, 51), config: DubinsConfig = DubinsConfig(),
             horizon: float = 2.0, accuracy: str = "very_high") -> np.ndarray:
    """Values (nx, ny, nθ) of the ``horizon``-second avoid problem (>= 0: safe)."""
    import hj_reachability as hj

    settings, dyn, hgrid, l = hj_problem(failure, grid, config, accuracy)
    v = hj.step(settings, dyn, hgrid, 0.0, l, -float(horizon), progress_bar=False)
    return np.asarray(v)


def safe_set_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of the safe sets ``{a >= 0}`` and ``{b >= 0}``."""
    sa, sb = np.asarray(a) >= 0, np.asarray(b) >= 0
    union = np.logical_or(sa, sb).sum()
    return float(np.logical_and(sa, sb).sum() / union) if union else 1.0
