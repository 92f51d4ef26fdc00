"""Latent transition pairs from encoded trajectories (plain arrays, world-model agnostic).

For N padded trajectories of T steps with posterior features ``feat`` (N, T, F), a target
latent ``target`` (N, T, D) (the authors use deter), actions (N, T, A) with ``action[:, t]``
taken after observing step t, and lengths (N,):

    inputs  (N, T-1, F + A)   concat(feat_t, a_t)
    targets (N, T-1, D)       target_{t+1}
    mask    (N, T-1) bool     t < length - 1: pairs across episode ends (into padding) are masked
"""

from __future__ import annotations

import numpy as np


def transition_pairs(feat, target, action, length):
    feat, target, action = (np.asarray(a, np.float32) for a in (feat, target, action))
    length = np.asarray(length)
    if feat.ndim != 3 or target.ndim != 3 or action.ndim != 3:
        raise ValueError(f"feat, target, action must be (N, T, .), got {feat.shape}, {target.shape}, {action.shape}")
    n, t = feat.shape[:2]
    if target.shape[:2] != (n, t) or action.shape[:2] != (n, t) or length.shape != (n,):
        raise ValueError(f"mismatched leading shapes: feat {feat.shape}, target {target.shape}, "
                         f"action {action.shape}, length {length.shape}")
    if t < 2:
        raise ValueError("need T >= 2 steps for transitions")
    if length.min() < 1 or length.max() > t:
        raise ValueError(f"lengths must lie in [1, T={t}]")
    inputs = np.concatenate([feat[:, :-1], action[:, :-1]], -1)
    targets = target[:, 1:]
    mask = np.arange(t - 1)[None, :] < (length[:, None] - 1)
    return inputs, targets, mask


def flat_valid(x, mask):
    """Rows of x (N, T', ...) where mask (N, T') holds, as (M, ...)."""
    return np.asarray(x)[np.asarray(mask, bool)]
