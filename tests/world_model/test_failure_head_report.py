"""``failure_head_report``: the class balance and the warnings a failure head's training data earn."""

import dataclasses

import numpy as np

from tests.world_model.synthetic import moving_dot
from unisafe_jax.world_model.evaluate import MIN_FAILURE_STEPS, failure_head_report


def _all_safe(traj):
    return dataclasses.replace(traj, label=np.where(traj.valid_mask(), 1, 0).astype(np.int8))


def _counts(traj):
    lab = traj.label[traj.valid_mask()]
    return int(np.sum(lab < 0)), int(lab.size)


GOOD = {"failure_balanced_accuracy": 0.95, "failure_counts": {"tp": 90, "fp": 2, "tn": 40, "fn": 3}}


def test_balanced_data_and_a_good_head_raise_nothing():
    train, held = moving_dot(64, seed=0), moving_dot(32, seed=1)
    rep = failure_head_report(train, held, GOOD)
    (tf, tn), (hf, hn) = _counts(train), _counts(held)     # the synthetic strip x < 0.2 is labelled failure
    assert tf >= MIN_FAILURE_STEPS and hf >= MIN_FAILURE_STEPS
    assert (rep["train_failure_steps"], rep["train_steps"], rep["held_failure_steps"], rep["held_steps"]) == (tf, tn, hf, hn)
    assert rep["warnings"] == [] and "note" not in rep


def test_no_failures_warn_unless_the_task_has_none_by_design():
    train, held = _all_safe(moving_dot(16, seed=0)), _all_safe(moving_dot(8, seed=1))
    ev = {"failure_balanced_accuracy": float("nan")}
    rep = failure_head_report(train, held, ev)
    assert len(rep["warnings"]) == 2
    assert "0 failure steps" in rep["warnings"][0] and "collect more failing" in rep["warnings"][0]
    assert "no failure step" in rep["warnings"][1]
    quiet = failure_head_report(train, held, ev, failures_expected=False)     # the Dubins OOD-only data
    assert quiet["warnings"] == [] and "OOD only" in quiet["note"]
    assert quiet["train_failure_steps"] == quiet["held_failure_steps"] == 0


def test_failures_where_none_were_expected_are_a_warning():
    train, held = moving_dot(64, seed=0), moving_dot(32, seed=1)
    rep = failure_head_report(train, held, GOOD, failures_expected=False)
    assert len(rep["warnings"]) == 1 and "although this data should have none" in rep["warnings"][0]
    assert "note" not in rep
    # failures in the training split only: still wrong labels
    rep = failure_head_report(train, _all_safe(held), {"failure_balanced_accuracy": float("nan")},
                              failures_expected=False)
    assert any("should have none" in w for w in rep["warnings"]) and "note" not in rep
    # and a head at chance is reported in either case
    at_chance = {"failure_balanced_accuracy": 0.5, "failure_counts": {"tp": 100, "fp": 30, "tn": 0, "fn": 0}}
    rep = failure_head_report(train, held, at_chance, failures_expected=False)
    assert any("at chance" in w for w in rep["warnings"])


def test_an_empty_split_is_not_taken_for_a_design_without_failures():
    train, held = _all_safe(moving_dot(16, seed=0)), _all_safe(moving_dot(8, seed=1))
    empty = dataclasses.replace(held, length=np.zeros_like(held.length))
    rep = failure_head_report(train, empty, {"failure_balanced_accuracy": float("nan")}, failures_expected=False)
    assert rep["held_steps"] == 0 and "note" not in rep
    assert any("no valid step" in w for w in rep["warnings"])
