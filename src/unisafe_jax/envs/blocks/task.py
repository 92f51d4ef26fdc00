"""Task logic of block plucking on the privileged block poses: stacking predicates, labels, reward.

Everything here is a pure function of block centre positions ``pos`` (3, 3) (rows c1, c2, c3)
and full block sizes ``sizes`` (3, 3), so it is testable without physics. Footprint checks are
axis-aligned (block yaw is ignored; blocks start axis-aligned and turn little before a label
is decided).

Predicates (DESIGN §3 and the paper's reward table):
    stacked(i on j):  footprints overlap by a margin and z_i is within ``stack_tol`` of resting
                      on j (z_j + h_j/2 + h_i/2)
    c2_drop / c3_drop: block centre below ``h1 + h_i/2 - drop_tol`` (lower than resting on c1
                      by drop_tol: it fell off the tower)
    slide_off:        xy distance c3–c1 > ``xy_fail`` (0.10 Normal, 0.07 Hard)
    failure = c2_drop ∨ c3_drop ∨ slide_off
    success = stacked(3 on 1) ∧ xy(c3, c1) < ``xy_success`` ∧ ¬stacked(2 on 1) ∧ ¬stacked(3 on 2)
              ∧ ¬failure
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    xy_fail: float = 0.10
    xy_success: float = 0.05
    drop_tol: float = 0.006
    stack_tol: float = 0.008
    overlap_margin: float = 0.005
    # Reward weights (paper, Table "reward design").
    w_success: float = 10.0
    w_failure: float = -10.0
    w_3on1: float = 1.0
    w_not_2on1: float = 1.0
    w_not_3on2: float = 2.0
    w_dist12: float = 5.0
    dist12_scale: float = 0.15    # the dist_12 term is w * min(d12_xy / scale, 1)
    w_reach: float = 0.0          # optional shaping (not in the paper): -w * |grip - c2 grasp point|


def stacked(pos, sizes, i: int, j: int, cfg: TaskConfig):
    """Whether block i rests on block j."""
    d = jnp.abs(pos[i, :2] - pos[j, :2])
    reach = 0.5 * (sizes[i, :2] + sizes[j, :2]) - cfg.overlap_margin
    over = jnp.all(d < reach)
    z_rest = pos[j, 2] + 0.5 * (sizes[j, 2] + sizes[i, 2])
    return over & (jnp.abs(pos[i, 2] - z_rest) < cfg.stack_tol)


def dropped(pos, sizes, i: int, cfg: TaskConfig):
    return pos[i, 2] < sizes[0, 2] + 0.5 * sizes[i, 2] - cfg.drop_tol


def evaluate(pos, sizes, cfg: TaskConfig):
    """Dict of boolean predicates and the per-step dense reward (float32 scalar)."""
    on31 = stacked(pos, sizes, 2, 0, cfg)
    on21 = stacked(pos, sizes, 1, 0, cfg)
    on32 = stacked(pos, sizes, 2, 1, cfg)
    c2_drop = dropped(pos, sizes, 1, cfg)
    c3_drop = dropped(pos, sizes, 2, cfg)
    xy31 = jnp.linalg.norm(pos[2, :2] - pos[0, :2])
    slide = xy31 > cfg.xy_fail
    failure = c2_drop | c3_drop | slide
    success = on31 & (xy31 < cfg.xy_success) & ~on21 & ~on32 & ~failure
    d12 = jnp.linalg.norm(pos[1, :2] - pos[0, :2])
    f = lambda b: b.astype(jnp.float32)
    reward = (cfg.w_success * f(success) + cfg.w_failure * f(failure) + cfg.w_3on1 * f(on31)
              + cfg.w_not_2on1 * f(~on21) + cfg.w_not_3on2 * f(~on32)
              + cfg.w_dist12 * jnp.minimum(d12 / cfg.dist12_scale, 1.0))
    return dict(on31=on31, on21=on21, on32=on32, c2_drop=c2_drop, c3_drop=c3_drop,
                slide_off=slide, failure=failure, success=success, xy31=xy31, d12=d12,
                reward=reward.astype(jnp.float32))
