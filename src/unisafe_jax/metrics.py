"""Classification of learned safety values against ground truth, rollout statistics, and the R² of a fit.

Convention (as in the paper): **positive = safe**. A false positive is a ground-truth unsafe
state that the learned value calls safe -- the dangerous error.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np


def binary_classification(pred_safe, true_safe, mask=None) -> dict[str, float]:
    """Confusion-matrix rates of ``pred_safe`` against ``true_safe`` (boolean arrays, same shape).

    Returns tp, fp, tn, fn counts and tpr (= recall), tnr, fpr, fnr, precision, f1, accuracy,
    balanced_accuracy. A rate whose denominator is zero is NaN (never silently 0 or 1).
    """
    pred = np.asarray(pred_safe)
    true = np.asarray(true_safe)
    if pred.shape != true.shape:
        raise ValueError(f"pred_safe shape {pred.shape} != true_safe shape {true.shape}")
    if pred.dtype != bool or true.dtype != bool:
        raise TypeError(f"expected boolean arrays, got {pred.dtype} and {true.dtype}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != pred.shape:
            raise ValueError(f"mask shape {mask.shape} != {pred.shape}")
        pred, true = pred[mask], true[mask]
    tp = int(np.sum(pred & true))
    fp = int(np.sum(pred & ~true))
    tn = int(np.sum(~pred & ~true))
    fn = int(np.sum(~pred & true))

    def ratio(a: int, b: int) -> float:
        return float(a) / b if b > 0 else float("nan")

    tpr = ratio(tp, tp + fn)
    tnr = ratio(tn, tn + fp)
    precision = ratio(tp, tp + fp)
    f1 = ratio(2 * tp, 2 * tp + fp + fn)
    return {
        "tp": tp, "fp": fp, "tn": tn, "fn": fn,
        "tpr": tpr, "recall": tpr, "tnr": tnr,
        "fpr": ratio(fp, fp + tn), "fnr": ratio(fn, fn + tp),
        "precision": precision, "f1": f1,
        "accuracy": ratio(tp + tn, tp + tn + fp + fn),
        "balanced_accuracy": 0.5 * (tpr + tnr),
    }


def mean_std(values_per_seed: list[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Mean and (population) standard deviation over seeds of every numeric key."""
    if not values_per_seed:
        return {}
    keys = [k for k, v in values_per_seed[0].items() if isinstance(v, (int, float))]
    out = {}
    for k in keys:
        arr = np.array([float(m[k]) for m in values_per_seed], dtype=np.float64)
        out[k] = {"mean": float(np.nanmean(arr)) if np.isfinite(arr).any() else float("nan"),
                  "std": float(np.nanstd(arr)) if np.isfinite(arr).any() else float("nan"),
                  "n": int(arr.size)}
    return out


def auroc(scores_neg, scores_pos) -> float:
    """Area under the ROC curve for ``scores_pos`` (should score higher) vs ``scores_neg``.

    Mann-Whitney U statistic with ties counted as one half.
    """
    neg = np.asarray(scores_neg, dtype=np.float64).ravel()
    pos = np.asarray(scores_pos, dtype=np.float64).ravel()
    if neg.size == 0 or pos.size == 0:
        raise ValueError("auroc needs at least one score in each class")
    if not (np.isfinite(neg).all() and np.isfinite(pos).all()):
        raise ValueError("auroc: scores contain NaN or inf")
    from scipy.stats import rankdata  # scipy is a dependency of jax

    ranks = rankdata(np.concatenate([neg, pos]))  # average ranks for ties
    r_pos = ranks[neg.size:].sum()
    u = r_pos - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))


def r_squared(pred, target):
    """Coefficient of determination along axis 0: ``1 - SSE / SST`` with SST about the target's mean.

    pred, target (M,) or (M, K) -> a float (1-D) or (K,) array; NaN where the target is constant."""
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.ndim not in (1, 2) or target.shape[0] < 1:
        raise ValueError(f"r_squared: pred {pred.shape} and target {target.shape} must be equal (M,) or (M, K), M >= 1")
    sse = np.sum((pred - target) ** 2, 0)
    sst = np.sum((target - target.mean(0)) ** 2, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = np.where(sst > 0, 1.0 - sse / np.where(sst > 0, sst, 1.0), np.nan)
    return float(r2) if pred.ndim == 1 else r2


def ridge_fit(x, y, ridge: float = 1e-2):
    """Ridge regression of ``y`` (n,) or (n, K) on the standardised features ``x`` (n, F): the bias is not
    penalised, the weights by ``ridge * n``. Returns the predictor (m, F) -> (m,) or (m, K).

    The linear probe of the latent pose (:func:`unisafe_jax.evaluation.dubins_imagination.latent_pose_probe`)
    and of a pull's doom (:func:`unisafe_jax.evaluation.foresight.ridge_direction`)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.ndim != 2 or y.ndim not in (1, 2) or x.shape[0] != y.shape[0] or x.shape[0] < 1:
        raise ValueError(f"ridge_fit: features must be (n, F) and targets (n,) or (n, K) with the same n >= 1, "
                         f"got {x.shape} and {y.shape}")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge_fit: ridge must be a finite number >= 0, got {ridge!r}")
    mu, sd = x.mean(0), x.std(0) + 1e-6
    f = x.shape[1]

    def design(v):
        v = np.asarray(v, np.float64)
        if v.ndim != 2 or v.shape[1] != f:
            raise ValueError(f"ridge_fit: the predictor takes (m, {f}) features, got {v.shape}")
        return np.concatenate([(v - mu) / sd, np.ones((len(v), 1))], 1)

    a = design(x)
    pen = ridge * len(a) * np.eye(a.shape[1])
    pen[-1, -1] = 0.0                                                           # the bias is not penalised
    w = np.linalg.solve(a.T @ a + pen, a.T @ y)
    return lambda v: design(v) @ w
