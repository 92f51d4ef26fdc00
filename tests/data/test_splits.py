"""Held-out split for world-model scoring (unisafe_jax.data.splits): failure metrics need both classes."""

import numpy as np
import pytest

from unisafe_jax.data.splits import world_model_split as _split  # noqa: N811
from tests.world_model.synthetic import moving_dot
from unisafe_jax.data.trajectories import save_trajectories


def _fails(traj):
    return np.any((np.asarray(traj.label) < 0) & traj.valid_mask(), axis=1)


def _only_safe(traj):
    return traj.select(np.flatnonzero(~_fails(traj)))


@pytest.fixture(scope="module")
def dots():
    return moving_dot(n=60, t=10, size=8, seed=3)


def test_auto_uses_train_holdout_when_calibration_has_no_failures(dots, tmp_path):
    save_trajectories(tmp_path / "train", dots)
    save_trajectories(tmp_path / "calibration", _only_safe(moving_dot(n=30, t=10, size=8, seed=4)))
    train, held, source = _split(tmp_path, 0.2, None)
    assert "train" in source
    assert train.num + held.num == dots.num
    # stratified: both trajectory kinds are held out in proportion, and held-out ones left training
    f = _fails(dots)
    assert _fails(held).sum() == round(0.2 * f.sum()) and (~_fails(held)).sum() == round(0.2 * (~f).sum())
    held_x = {a.tobytes() for a in np.asarray(held.action)}
    assert not held_x & {a.tobytes() for a in np.asarray(train.action)}
    # reproducible
    assert np.array_equal(np.asarray(_split(tmp_path, 0.2, None)[1].action), np.asarray(held.action))
    # forced calibration keeps all of train (and its failure metrics would be undefined)
    train_c, held_c, source_c = _split(tmp_path, 0.2, None, "calibration")
    assert source_c == "calibration" and train_c.num == dots.num and not _fails(held_c).any()


def test_select_is_applied_before_the_holdout(dots, tmp_path):
    """``select`` picks trajectories of the loaded train split first; the hold-out then comes from
    those only (so a subset chosen by position, as policy_subset does, is never misaligned)."""
    save_trajectories(tmp_path / "train", dots)
    save_trajectories(tmp_path / "calibration", _only_safe(moving_dot(n=30, t=10, size=8, seed=4)))
    first = dots.select(np.arange(40))
    train, held, source = _split(tmp_path, 0.2, None, select=lambda t: t.select(np.arange(40)))
    assert "train" in source and train.num + held.num == 40
    chosen = {a.tobytes() for a in np.asarray(first.action)}
    assert {a.tobytes() for a in np.asarray(held.action)} <= chosen
    assert {a.tobytes() for a in np.asarray(train.action)} <= chosen


def test_auto_uses_calibration_when_it_has_both_classes(dots, tmp_path):
    save_trajectories(tmp_path / "train", dots)
    save_trajectories(tmp_path / "calibration", moving_dot(n=30, t=10, size=8, seed=4))
    train, held, source = _split(tmp_path, 0.2, None)
    assert source == "calibration" and train.num == dots.num and held.num == 30
    assert _split(tmp_path, 0.2, None, "train")[1].num == 12


def test_split_errors(dots, tmp_path):
    save_trajectories(tmp_path / "train", dots)
    with pytest.raises(FileNotFoundError, match="calibration"):
        _split(tmp_path, 0.2, None, "calibration")
    with pytest.raises(ValueError, match="eval_split"):
        _split(tmp_path, 0.2, None, "test")
    one = tmp_path / "one"
    save_trajectories(one / "train", dots.select(np.array([0])))
    with pytest.raises(ValueError, match="eval_fraction"):
        _split(one, 0.2, None)
