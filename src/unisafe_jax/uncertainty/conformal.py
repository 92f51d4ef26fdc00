"""Trajectory-level, class-conditional (ID-only) conformal calibration of the OOD threshold.

For N held-out in-distribution trajectories with per-step uncertainties ``u_t``:

1. per-trajectory score ``Q_i`` = the ``ceil((1 - alpha_trans) n_i)``-th smallest of its ``n_i``
   valid ``u_t`` (the "inverted CDF" quantile, numpy ``method='inverted_cdf'``): the smallest
   value with at least a ``1 - alpha_trans`` fraction of the trajectory at or below it, so at
   most ``alpha_trans * n_i`` steps exceed ``Q_i``. ``alpha_trans = 0`` gives the maximum.
2. ``epsilon_hat`` = the ``k = ceil((1 - alpha_cal)(N + 1))``-th smallest ``Q_i``.

For an exchangeable ID test trajectory, ``P(Q_test <= epsilon_hat) >= 1 - alpha_cal``; conditional
on the calibration set the coverage is distributed ``Beta(k, N + 1 - k) = Beta(N + 1 - l, l)`` with
``l = N + 1 - k = floor((N + 1) alpha_cal)`` (continuous scores, no ties).

**Windows** (``window = W > 1``, not in the paper): each step's score is first replaced by the maximum
of ``u`` over the W transitions starting there (:func:`window_max`), so the guarantee reads "at most
alpha_trans of an ID trajectory's W-step windows hold any transition above epsilon_hat". That is the
event a reach-avoid value with a W-step horizon scores (one exceedance anywhere in the window makes the
state unsafe), whereas the paper's per-transition quantile lets up to alpha_trans of the transitions
exceed -- on the block task's quick model 3 % of ID transitions did, and 37-44 % of the 30-step ID
windows held one (issue 30). ``W = 1`` is the paper's calibration.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

QUANTILE_METHOD = "inverted_cdf"  # the ceil(q n)-th order statistic


def _ceil(x: float) -> int:
    return int(math.ceil(round(x, 9)))  # 0.95 * 20 must give 19, not 20


def _check_alpha(name: str, value: float, allow_zero: bool) -> float:
    value = float(value)
    lo_ok = value >= 0 if allow_zero else value > 0
    if not (lo_ok and value < 1):
        raise ValueError(f"{name} must lie in {'[0' if allow_zero else '(0'}, 1), got {value}")
    return value


def min_calibration_size(alpha_cal: float) -> int:
    """Smallest N with ``ceil((1 - alpha_cal)(N + 1)) <= N`` (a finite threshold exists)."""
    alpha_cal = _check_alpha("alpha_cal", alpha_cal, allow_zero=False)
    n = 1
    while _ceil((1 - alpha_cal) * (n + 1)) > n:
        n += 1
    return n


def trajectory_scores(scores, lengths, alpha_trans: float) -> np.ndarray:
    """Per-trajectory nonconformity ``Q_i`` (N,) from padded per-step scores (N, T), lengths (N,).

    ``lengths[i]`` counts the valid leading entries of ``scores[i]``; entries past it are ignored
    (may be NaN); valid entries must be finite.
    """
    scores = np.asarray(scores, dtype=np.float64)
    lengths = np.asarray(lengths)
    if scores.ndim != 2:
        raise ValueError(f"scores must have shape (N, T), got {scores.shape}")
    n, t = scores.shape
    if lengths.shape != (n,):
        raise ValueError(f"lengths must have shape (N={n},), got {lengths.shape}")
    if not np.issubdtype(lengths.dtype, np.integer):
        if not np.all(np.mod(lengths, 1) == 0):
            raise ValueError("lengths must be integers")
        lengths = lengths.astype(np.int64)
    if n == 0:
        raise ValueError("need at least one calibration trajectory")
    if lengths.min() < 1 or lengths.max() > t:
        bad = int(np.nonzero((lengths < 1) | (lengths > t))[0][0])
        raise ValueError(f"lengths must lie in [1, T={t}]; trajectory {bad} has length {lengths[bad]}")
    alpha_trans = _check_alpha("alpha_trans", alpha_trans, allow_zero=True)
    valid = np.arange(t)[None, :] < lengths[:, None]
    if not np.isfinite(scores[valid]).all():
        i, j = np.argwhere(valid & ~np.isfinite(scores))[0]
        raise ValueError(f"scores contain NaN or inf on a valid step (trajectory {i}, step {j})")
    padded = np.where(valid, scores, np.inf)
    srt = np.sort(padded, axis=1)
    rank = np.array([max(_ceil((1 - alpha_trans) * m), 1) for m in lengths])  # 1-based
    return srt[np.arange(n), rank - 1]


def window_max(scores, lengths, window: int) -> np.ndarray:
    """Sliding-window maximum of padded per-step scores (N, T): entry (i, t), t < lengths[i], is
    ``max(scores[i, t : min(t + window, lengths[i])])`` (windows are cut at the trajectory's end);
    entries past ``lengths[i]`` are NaN. ``window = 1`` returns the valid scores unchanged."""
    scores = np.asarray(scores, dtype=np.float64)
    lengths = np.asarray(lengths).astype(np.int64)
    if int(window) != window or window < 1:
        raise ValueError(f"window must be an integer >= 1, got {window}")
    if scores.ndim != 2 or lengths.shape != scores.shape[:1]:
        raise ValueError(f"scores (N, T) and lengths (N,) expected, got {scores.shape} and {lengths.shape}")
    n, t = scores.shape
    valid = np.arange(t)[None, :] < lengths[:, None]
    x = np.where(valid, scores, -np.inf)
    out = x.copy()
    for k in range(1, min(int(window), t)):       # out[:, j] = max(x[:, j], ..., x[:, j + k])
        out[:, :t - k] = np.maximum(out[:, :t - k], x[:, k:])
    return np.where(valid, out, np.nan)


def calibrate_threshold(scores, lengths, alpha_trans: float, alpha_cal: float, window: int = 1
                        ) -> tuple[float, dict[str, Any]]:
    """Conformal OOD threshold ``epsilon_hat`` and a report (see the module docstring).

    scores (N, T) per-step uncertainties of N padded ID calibration trajectories; lengths (N,);
    ``window``: score each step by the maximum over its next ``window`` transitions first (1: the
    paper's per-transition score). Raises ``ValueError`` when N is too small for ``alpha_cal``
    (naming the smallest N that works), on NaN scores, mismatched shapes or lengths outside [1, T].
    """
    from scipy import stats

    alpha_cal = _check_alpha("alpha_cal", alpha_cal, allow_zero=False)
    q = trajectory_scores(window_max(scores, lengths, window) if window != 1 else scores, lengths, alpha_trans)
    n = q.shape[0]
    k = _ceil((1 - alpha_cal) * (n + 1))
    if k > n:
        raise ValueError(
            f"calibration set too small: alpha_cal={alpha_cal} needs the {k}-th smallest of N={n} "
            f"scores; use at least N={min_calibration_size(alpha_cal)} trajectories (or a larger alpha_cal)")
    q_sorted = np.sort(q)
    eps = float(q_sorted[k - 1])
    l = n + 1 - k
    beta = stats.beta(n + 1 - l, l)
    report = {
        "num_trajectories": n,
        "order_statistic": k,
        "alpha_trans": float(alpha_trans),
        "alpha_cal": alpha_cal,
        "window": int(window),
        "trajectory_quantile_method": QUANTILE_METHOD,
        "beta_l": l,
        "coverage_beta_params": [n + 1 - l, l],
        "coverage_mean": float(beta.mean()),
        "coverage_q05": float(beta.ppf(0.05)),
        "calibration_fraction_covered": float(np.mean(q <= eps)),
        "trajectory_score_min": float(q_sorted[0]),
        "trajectory_score_max": float(q_sorted[-1]),
    }
    return eps, report
