"""Which trajectories a world model is scored on (held out of training).

The failure head's balanced accuracy needs both safe and failure steps. The Dubins calibration
split is expert-only (no failures), so :func:`world_model_split` scores a seeded hold-out of the
training trajectories instead, stratified on whether a trajectory fails and left out of training.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unisafe_jax.data.trajectories import Trajectories, load_trajectories

EVAL_SPLITS = ("auto", "calibration", "train")


def has_both_classes(traj: Trajectories) -> bool:
    lab = np.asarray(traj.label)[traj.valid_mask()]
    return bool(np.any(lab < 0) and np.any(lab > 0))


def stratified_holdout(train: Trajectories, eval_fraction: float, seed: int = 0) -> tuple[Trajectories, Trajectories]:
    """Seeded hold-out of ``eval_fraction`` of the trajectories, stratified on whether a trajectory
    contains a failure (so the failure metrics have both classes) -> (kept, held out)."""
    fails = np.any((np.asarray(train.label) < 0) & train.valid_mask(), axis=1)
    rng = np.random.default_rng(seed)
    held = []
    for group in (np.flatnonzero(fails), np.flatnonzero(~fails)):
        k = int(round(eval_fraction * group.size))
        if group.size > 1:
            k = min(max(k, 1), group.size - 1)  # at least one held out, one kept, where there are two
        held.append(rng.choice(group, k, replace=False) if k > 0 else group[:0])
    held = np.sort(np.concatenate(held))
    if held.size == 0 or held.size >= train.num:
        raise ValueError(f"eval_fraction {eval_fraction} of {train.num} train trajectories holds out "
                         f"{held.size}: need at least one held out and one left to train on")
    keep = np.setdiff1d(np.arange(train.num), held)
    return train.select(keep), train.select(held)


def world_model_split(data: Path, eval_fraction: float = 0.1, max_eval: int | None = None,
                      eval_split: str = "auto", select=None) -> tuple[Trajectories, Trajectories, str]:
    """(train, held-out, description) from a dataset directory. ``eval_split``: ``calibration``
    (the calibration split), ``train`` (a stratified hold-out of train) or ``auto``: calibration
    when it holds both safe and failure steps, otherwise a hold-out of train when train has both,
    otherwise calibration. ``max_eval`` keeps a seeded subset of the held-out trajectories.
    ``select``: a function of the loaded train split applied before any hold-out is taken from it
    (e.g. :func:`unisafe_jax.data.dubins.policy_subset`)."""
    if eval_split not in EVAL_SPLITS:
        raise ValueError(f"eval_split must be auto, calibration or train, got {eval_split!r}")
    data = Path(data)
    train = load_trajectories(data / "train")
    if select is not None:
        train = select(train)
    has_cal = (data / "calibration").exists()
    if eval_split == "calibration" and not has_cal:
        raise FileNotFoundError(f"{data / 'calibration'}: missing (asked for --eval-split calibration)")
    held, source = None, "calibration"
    if has_cal and eval_split != "train":
        held = load_trajectories(data / "calibration")
        if eval_split == "auto" and not has_both_classes(held) and has_both_classes(train):
            held = None  # its failure balanced accuracy would be undefined: score a hold-out of train
    if held is None:
        train, held = stratified_holdout(train, eval_fraction)
        source = f"stratified {held.num} of train (held out of training)"
    if max_eval is not None and held.num > max_eval:  # a seeded subset (splits may be ordered by policy)
        held = held.select(np.sort(np.random.default_rng(0).choice(held.num, max_eval, replace=False)))
    return train, held, source


__all__ = ["has_both_classes", "stratified_holdout", "world_model_split", "EVAL_SPLITS"]
