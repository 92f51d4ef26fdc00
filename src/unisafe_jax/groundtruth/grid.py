"""Grid value iteration for the discrete-time Dubins safety value (privileged ground truth).

Solves, on an ``(nx, ny, nθ)`` grid over ``[-view, view]^2 x [0, 2π)``,

    V(s) = min{ l(s), max_a V(f(s, a)) }        f = one Dubins step (``envs.dubins.step``)

either to convergence (stop when ``max |V_{k+1} - V_k| < tol``) or for a finite number of
steps, starting from ``V_0 = l`` (so ``V_k`` is the k-step safety value and decreases in k).

Discretisation (what makes it fast and accurate):

* Axes follow hj_reachability: x and y include both endpoints, θ is periodic without the
  endpoint (``θ_j = 2πj/nθ``). Values between nodes are trilinear, periodic in θ.
* Because f moves the position by ``v·dt·(cos θ_j, sin θ_j)`` (depends on the node's θ only)
  and the heading by ``dt·u_a`` (the same for every node), ``V(f(s, a))`` at all nodes is a
  fixed fractional roll along θ followed by per-θ-slice fractional shifts along x and y:
  two-tap stencils (``take_along_axis``), no general 8-point gathers.
* **Interpolation diffusion.** With dt = 0.05 a step moves ~1 cell in xy but only ~0.5 cell in
  θ on a 51-point θ axis, and every backup re-interpolates (on 51³ the bands value then creeps
  and never meets tol = 1e-6). We therefore solve on an internal grid refined by
  ``refine = (r_xy, r_θ)`` and return the values at the requested nodes, which are a subset
  of the internal ones. ``refine="auto"`` (default) picks the smallest factors with a turn step
  of >= 1 θ-cell and an xy spacing <= v·dt/2: (2, 2) for 51³ (internal 101 x 101 x 102, a
  turn step is 1.015 θ-cells), (1, 1) for 101³. Measured on 51³ against a (4, 8)-refined
  solve, the sign of V differs at 0.18% of nodes with (1, 1) and 0.003% with (2, 2)
  (obstacle); 0.54% and 0% (bands). ``refine=(1, 1)`` solves on the requested grid itself.
* **Leaving the grid.** A successor outside ``[-view, view]`` in x or y is clamped to the grid
  edge (zero-gradient extrapolation, as hj_reachability's ``extrapolate`` boundary). For the
  bands failure this is exact in x (the problem is x-invariant); for the disc the edge is
  0.6 m from the obstacle, and states there are safe either way. ``value()`` clamps the same.

The result is a :class:`GroundTruth` pytree with ``value(states)``, ``safe_action(states)``,
``save(path)``; :func:`load_groundtruth` reads it back (validated).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from unisafe_jax.envs.dubins import (DISCRETE_ACTIONS, DubinsConfig, TWO_PI, _check_state,
                                     check_failure, margin_fn, step)
from unisafe_jax.io import atomic_save_npz

GT_FORMAT = "unisafe_jax.groundtruth"
GT_VERSION = 1


def make_axes(grid: Sequence[int], config: DubinsConfig = DubinsConfig()):
    """x (nx,), y (ny,), θ (nθ,) axes as float32 numpy arrays (see the module docstring)."""
    grid = tuple(int(g) for g in grid)
    if len(grid) != 3 or min(grid) < 3:
        raise ValueError(f"grid must be three sizes (nx, ny, nθ), each >= 3, got {grid}")
    nx, ny, nt = grid
    x = np.linspace(-config.view, config.view, nx, dtype=np.float64)
    y = np.linspace(-config.view, config.view, ny, dtype=np.float64)
    th = TWO_PI * np.arange(nt, dtype=np.float64) / nt
    return x.astype(np.float32), y.astype(np.float32), th.astype(np.float32)


def interpolate(values: jax.Array, x: jax.Array, y: jax.Array, theta: jax.Array,
                states: jax.Array) -> jax.Array:
    """Trilinear interpolation of ``values`` (nx, ny, nθ) at states (..., 3) -> (...).

    x, y are clamped to the grid (edge extrapolation); θ is periodic.
    """
    states = _check_state(states)
    nx, ny, nt = values.shape
    dx = (x[-1] - x[0]) / (nx - 1)
    dy = (y[-1] - y[0]) / (ny - 1)
    dth = TWO_PI / nt
    px = jnp.clip((states[..., 0] - x[0]) / dx, 0.0, nx - 1.0)
    py = jnp.clip((states[..., 1] - y[0]) / dy, 0.0, ny - 1.0)
    pt = jnp.mod(states[..., 2] / dth, float(nt))
    ix = jnp.clip(jnp.floor(px).astype(jnp.int32), 0, nx - 2)
    iy = jnp.clip(jnp.floor(py).astype(jnp.int32), 0, ny - 2)
    it = jnp.clip(jnp.floor(pt).astype(jnp.int32), 0, nt - 1)
    wx, wy, wt = px - ix, py - iy, pt - it
    it1 = (it + 1) % nt
    out = 0.0
    for cx, fx in ((ix, 1 - wx), (ix + 1, wx)):
        for cy, fy in ((iy, 1 - wy), (iy + 1, wy)):
            for ct, ft in ((it, 1 - wt), (it1, wt)):
                out = out + fx * fy * ft * values[cx, cy, ct]
    return out


@struct.dataclass
class GroundTruth:
    """Safety value on a grid. ``values`` (nx, ny, nθ) at nodes ``x`` (nx,), ``y`` (ny,), ``theta`` (nθ,)."""

    x: jax.Array
    y: jax.Array
    theta: jax.Array
    values: jax.Array
    actions: jax.Array                     # (A,) turn rates of the action set
    config: DubinsConfig = struct.field(pytree_node=False, default=DubinsConfig())
    failure: str = struct.field(pytree_node=False, default="obstacle")
    info_items: tuple = struct.field(pytree_node=False, default=())   # hashable (key, value) pairs

    @property
    def info(self) -> dict:
        """Solve record: iterations, last_change, solve_seconds, internal_grid, refine, horizon, tol."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.info_items}

    @property
    def grid(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.values.shape)

    def value(self, states: jax.Array) -> jax.Array:
        """Interpolated V at states (..., 3) -> (...)."""
        return interpolate(self.values, self.x, self.y, self.theta, states)

    def next_values(self, states: jax.Array) -> jax.Array:
        """V(f(s, a)) for every action: states (..., 3) -> (..., A)."""
        states = _check_state(states)
        nxt = jax.vmap(lambda u: step(states, u, self.config), out_axes=-2)(self.actions)
        return self.value(nxt)

    def safe_action(self, states: jax.Array) -> jax.Array:
        """argmax_a V(f(s, a)) as an int32 index into ``actions``: (..., 3) -> (...)."""
        return jnp.argmax(self.next_values(states), axis=-1).astype(jnp.int32)

    def safe_fraction(self) -> float:
        return float(jnp.mean(self.values >= 0))

    def save(self, path) -> Path:
        """Write an .npz (atomic): arrays value, x, y, theta, actions + JSON metadata."""
        import json
        meta = {"format": GT_FORMAT, "format_version": GT_VERSION, "failure": self.failure,
                "config": {k: getattr(self.config, k) for k in self.config.__dataclass_fields__},
                "info": self.info}
        return atomic_save_npz(path, value=np.asarray(self.values, np.float32),
                               x=np.asarray(self.x), y=np.asarray(self.y),
                               theta=np.asarray(self.theta), actions=np.asarray(self.actions),
                               meta=np.array(json.dumps(meta, default=float)))


def load_groundtruth(path) -> GroundTruth:
    """Read a file written by :meth:`GroundTruth.save`; ``ValueError`` naming the problem if invalid."""
    import json
    import zipfile

    from unisafe_jax.config_io import config_from_dict
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such ground-truth file")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: np.asarray(f[k]) for k in f.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path}: cannot read ground truth ({e}); the file may be truncated") from None
    missing = [k for k in ("value", "x", "y", "theta", "actions", "meta") if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing arrays {missing}")
    meta = json.loads(str(arrays["meta"]))
    if meta.get("format") != GT_FORMAT or meta.get("format_version") != GT_VERSION:
        raise ValueError(f"{path}: not a {GT_FORMAT} v{GT_VERSION} file "
                         f"(format={meta.get('format')!r}, version={meta.get('format_version')!r})")
    v = arrays["value"]
    axes = (arrays["x"], arrays["y"], arrays["theta"])
    if v.ndim != 3 or tuple(a.ndim for a in axes) != (1, 1, 1) or v.shape != tuple(a.shape[0] for a in axes):
        raise ValueError(f"{path}: value has shape {v.shape} but axes have lengths "
                         f"{[a.shape for a in axes]}; expected value (nx, ny, nθ)")
    if not np.isfinite(v).all():
        raise ValueError(f"{path}: value contains NaN or inf")
    cfg = config_from_dict(DubinsConfig, meta["config"], source=path)
    return GroundTruth(x=jnp.asarray(axes[0]), y=jnp.asarray(axes[1]), theta=jnp.asarray(axes[2]),
                       values=jnp.asarray(v, jnp.float32), actions=jnp.asarray(arrays["actions"], jnp.float32),
                       config=cfg, failure=check_failure(meta["failure"]),
                       info_items=_info_items(meta.get("info", {})))


def _info_items(info: dict) -> tuple:
    return tuple((str(k), tuple(v) if isinstance(v, list) else v) for k, v in info.items())


# ----------------------------------------------------------------------------- the solver


def _stencils(x, y, th, actions, config: DubinsConfig):
    """Precomputed two-tap stencils of one Dubins step on the grid (numpy, float64 math)."""
    nx, ny, nt = len(x), len(y), len(th)
    hx = (float(x[-1]) - float(x[0])) / (nx - 1)
    hy = (float(y[-1]) - float(y[0])) / (ny - 1)
    thd = TWO_PI * np.arange(nt) / nt
    d = config.v * config.dt

    def axis_stencil(n, h, disp):  # disp (nt,) displacement along the axis in metres
        pos = np.arange(n)[:, None] + disp[None, :] / h          # (n, nt) source coordinate
        pos = np.clip(pos, 0.0, n - 1.0)
        i0 = np.clip(np.floor(pos), 0, n - 2).astype(np.int32)
        return i0, (pos - i0).astype(np.float32)

    ix, wx = axis_stencil(nx, hx, d * np.cos(thd))
    iy, wy = axis_stencil(ny, hy, d * np.sin(thd))
    shift = config.dt * np.asarray(actions, np.float64) / (TWO_PI / nt)   # θ cells per step
    kt = np.floor(shift).astype(np.int32)
    wt = (shift - kt).astype(np.float32)
    return ix, wx, iy, wy, kt, wt


def _backup_fn(stencils) -> Callable[[jax.Array], jax.Array]:
    """``Q(V)`` (nx, ny, nθ) -> max_a V(f(s, a)) at every node."""
    ix, wx, iy, wy, kt, wt = stencils
    ix, wx = jnp.asarray(ix)[:, None, :], jnp.asarray(wx)[:, None, :]     # (nx, 1, nθ)
    iy, wy = jnp.asarray(iy)[None, :, :], jnp.asarray(wy)[None, :, :]     # (1, ny, nθ)
    kt, wt = [int(k) for k in kt], [float(w) for w in wt]

    def backup(V):
        best = None
        for k, w in zip(kt, wt):
            W = jnp.roll(V, -k, axis=2)
            if w > 0.0:
                W = (1.0 - w) * W + w * jnp.roll(V, -k - 1, axis=2)
            W = (1.0 - wx) * jnp.take_along_axis(W, ix, axis=0) + wx * jnp.take_along_axis(W, ix + 1, axis=0)
            W = (1.0 - wy) * jnp.take_along_axis(W, iy, axis=1) + wy * jnp.take_along_axis(W, iy + 1, axis=1)
            best = W if best is None else jnp.maximum(best, W)
        return best

    return backup


def value_iteration(margin: jax.Array, backup: Callable, steps: int | None = None,
                    tol: float = 1e-6, max_iter: int = 2_000):
    """Iterate ``V <- min(l, backup(V))`` from ``V = l`` (jit this).

    ``steps`` given: exactly that many backups (finite horizon). Otherwise until the max
    change is below ``tol`` or ``max_iter`` (``info["converged"]`` says which). Returns ``(V, iterations, last_change)``.
    """
    def body(carry):
        V, it, _ = carry
        Vn = jnp.minimum(margin, backup(V))
        return Vn, it + 1, jnp.max(jnp.abs(Vn - V))

    init = (margin, jnp.int32(0), jnp.asarray(jnp.inf, margin.dtype))
    if steps is not None:
        return jax.lax.fori_loop(0, steps, lambda i, c: body(c), init)
    return jax.lax.while_loop(lambda c: (c[2] >= tol) & (c[1] < max_iter), body, init)


def make_solver(failure_or_margin, grid: Sequence[int], config: DubinsConfig = DubinsConfig(),
                actions=DISCRETE_ACTIONS, horizon: float | None = None, tol: float = 1e-6,
                max_iter: int = 2_000):
    """A jitted ``solve() -> (V_internal, iterations, last_change)`` plus its axes (no refinement).

    ``failure_or_margin`` is a failure name or a margin callable (..., 3) -> (...).
    """
    margin = (margin_fn(failure_or_margin, config) if isinstance(failure_or_margin, str)
              else failure_or_margin)
    x, y, th = make_axes(grid, config)
    actions = np.asarray(actions, np.float32).reshape(-1)
    if actions.size < 1 or not np.isfinite(actions).all():
        raise ValueError(f"actions must be a non-empty finite 1-D array, got {actions}")
    if not (tol > 0):
        raise ValueError(f"tol must be > 0, got {tol}")
    steps = None
    if horizon is not None:
        if horizon < 0:
            raise ValueError(f"horizon must be >= 0 seconds, got {horizon}")
        steps = int(round(horizon / config.dt))
    backup = _backup_fn(_stencils(x, y, th, actions, config))
    S = jnp.stack(jnp.meshgrid(jnp.asarray(x), jnp.asarray(y), jnp.asarray(th), indexing="ij"), -1)
    l_grid = jnp.asarray(margin(S), jnp.float32)
    if l_grid.shape != tuple(grid):
        raise ValueError(f"margin function returned shape {l_grid.shape}, expected {tuple(grid)}")

    @jax.jit
    def solve(l):
        return value_iteration(l, backup, steps=steps, tol=tol, max_iter=max_iter)

    return (lambda: solve(l_grid)), (x, y, th), actions


def auto_refine(grid: Sequence[int], config: DubinsConfig = DubinsConfig(), actions=DISCRETE_ACTIONS):
    """(r_xy, r_θ) for ``refine="auto"``.

    r_θ: among the 5 smallest factors giving a turn step >= 1 θ-cell, the one whose step is
    closest to a whole number of cells (fractional θ shifts diffuse and make the converged
    solve creep: 51 -> 2 (1.015 cells), 101 -> 1 (1.005), 17 -> 6 (1.015)). r_xy: smallest
    factor with xy spacing <= v·dt/2.
    """
    nx, ny, nt = (int(g) for g in grid)
    turn = config.dt * float(np.max(np.abs(np.asarray(actions))))
    rt = 1
    if turn > 0:
        r0 = max(1, math.ceil(TWO_PI / turn / nt - 1e-9))
        frac = lambda r: abs(turn * r * nt / TWO_PI - round(turn * r * nt / TWO_PI))
        rt = min(range(r0, r0 + 5), key=lambda r: (round(frac(r), 2), r))
    h = 2.0 * config.view / (min(nx, ny) - 1)
    rxy = max(1, math.ceil(h / (0.5 * config.v * config.dt) - 1e-9))
    return rxy, rt


def solve_grid(failure_or_margin, grid: Sequence[int] = (51, 51, 51), config: DubinsConfig = DubinsConfig(),
               actions=DISCRETE_ACTIONS, horizon: float | None = None, tol: float = 1e-6,
               refine="auto", max_iter: int = 2_000,
               failure_name: str = "custom", warm_timing: bool = False) -> GroundTruth:
    """Solve on the grid refined by ``refine=(r_xy, r_θ)`` and return the values at ``grid``'s nodes.

    ``info["solve_seconds"]`` includes compilation; with ``warm_timing`` the compiled solver runs
    a second time and ``info["warm_solve_seconds"]`` is that run alone.
    """
    grid = tuple(int(g) for g in grid)
    make_axes(grid, config)  # validates
    rxy, rt = auto_refine(grid, config, actions) if isinstance(refine, str) and refine == "auto" else \
        (int(r) for r in refine)
    if rxy < 1 or rt < 1:
        raise ValueError(f"refine factors must be >= 1, got {refine}")
    fine = (rxy * (grid[0] - 1) + 1, rxy * (grid[1] - 1) + 1, rt * grid[2])
    solve, _, actions = make_solver(failure_or_margin, fine, config, actions, horizon, tol, max_iter)
    t0 = time.perf_counter()
    V, iters, change = jax.block_until_ready(solve())
    seconds = time.perf_counter() - t0
    warm = None
    if warm_timing:  # a second call of the compiled solver: the solve alone
        t0 = time.perf_counter()
        jax.block_until_ready(solve())
        warm = time.perf_counter() - t0
    V = np.asarray(V)[::rxy, ::rxy, ::rt]
    x, y, th = make_axes(grid, config)
    info = {"iterations": int(iters), "last_change": float(change), "solve_seconds": seconds,
            "warm_solve_seconds": warm,
            "internal_grid": list(fine), "refine": [rxy, rt], "horizon": horizon, "tol": tol,
            "converged": bool(horizon is None and float(change) < tol)}
    return GroundTruth(x=jnp.asarray(x), y=jnp.asarray(y), theta=jnp.asarray(th),
                       values=jnp.asarray(V, jnp.float32), actions=jnp.asarray(actions),
                       config=config, failure=failure_name, info_items=_info_items(info))


def solve_dubins(failure: str, grid: Sequence[int] = (51, 51, 51), config: DubinsConfig = DubinsConfig(),
                 horizon: float | None = None, tol: float = 1e-6, refine="auto",
                 actions=DISCRETE_ACTIONS, max_iter: int = 2_000, warm_timing: bool = False) -> GroundTruth:
    """Ground truth for a named failure ("obstacle", "bands", "obstacle_rect").

    ``horizon=None``: converged (infinite-horizon) value; else the ``round(horizon/dt)``-step value.
    ``info`` records iterations, last change, solve seconds (incl. compilation) and the internal grid.
    """
    check_failure(failure)
    if isinstance(grid, int):
        grid = (grid, grid, grid)
    return solve_grid(failure, grid, config, actions, horizon, tol, refine, max_iter, failure_name=failure,
                      warm_timing=warm_timing)
