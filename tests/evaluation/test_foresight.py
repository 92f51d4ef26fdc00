"""Foresight of failure (issue 30): labels and the alive set by hand, the AUROC against a brute-force pair
count, the ridge probe against planted signals, and a curve whose signal appears at a known step."""

import numpy as np
import pytest

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.evaluation.foresight import (
    alive_at,
    doomed_and_first_failure,
    foresight_curve,
    intervention_lead,
    ranking_auroc,
    ridge_direction,
)


def _traj(label, length, state):
    n, t = label.shape
    return Trajectories(obs={"x": state.astype(np.float32)}, action=np.zeros((n, t, 1), np.float32),
                        label=label.astype(np.int8), state=state.astype(np.float32),
                        is_first=np.arange(t)[None].repeat(n, 0) == 0, is_last=np.arange(t)[None] == (length[:, None] - 1),
                        length=length.astype(np.int32))


def test_labels_and_alive_set_by_hand():
    label = np.ones((4, 6), np.int8)
    label[0, 3:] = -1          # fails at 3
    label[1, 5] = -1           # fails at 5, but trajectory 1 has length 5: padding, not a failure
    label[3, 1] = -1           # fails at 1
    traj = _traj(label, np.array([6, 5, 4, 6]), np.zeros((4, 6, 1)))
    doomed, first = doomed_and_first_failure(traj)
    assert doomed.tolist() == [True, False, False, True]
    assert first.tolist() == [3, -1, -1, 1]
    # alive at t = 2: length > 3 and no failure at or before 2 -> 0 (fails at 3), 1 (len 5), 2 (len 4); not 3
    assert alive_at(traj, first, 2).tolist() == [0, 1, 2]
    # t = 3: 0 has failed, 2 has no transition out of step 3
    assert alive_at(traj, first, 3).tolist() == [1]


def test_ranking_auroc_matches_a_pair_count_and_inverts():
    rng = np.random.default_rng(0)
    s, y = rng.normal(size=60).round(1), rng.random(60) < 0.4       # rounded: ties count one half
    pos, neg = s[y], s[~y]
    brute = np.mean([(p > q) + 0.5 * (p == q) for p in pos for q in neg])
    assert ranking_auroc(s, y) == pytest.approx(brute)
    assert ranking_auroc(-s, y) == pytest.approx(1 - brute)
    assert np.isnan(ranking_auroc(s, np.ones(60, bool)))


def test_ridge_probe_finds_a_planted_direction_and_not_noise():
    rng = np.random.default_rng(1)
    w = rng.normal(size=8)
    x_fit, x_new = rng.normal(size=(300, 8)) * 3.0 + 5.0, rng.normal(size=(300, 8)) * 3.0 + 5.0
    lab = lambda x: (x - 5.0) @ w + 0.3 * rng.normal(size=len(x)) > 0
    direction = ridge_direction(x_fit, lab(x_fit))
    assert ranking_auroc(direction(x_new), lab(x_new)) > 0.97
    noise = ridge_direction(x_fit, rng.random(300) < 0.5)
    assert abs(ranking_auroc(noise(x_new), rng.random(300) < 0.5) - 0.5) < 0.12
    with pytest.raises(ValueError, match="features must be"):
        ridge_direction(x_fit[:, 0], lab(x_fit))


def test_curve_sees_the_signal_only_from_the_step_it_appears():
    """Doom is drawn per trajectory and written into the state from step 4 on (noise before); doomed
    trajectories fail at step 8. The probe is at chance before 4 and near 1 from 4; after the failure
    step nothing is alive that is doomed, so those steps are left out."""
    rng = np.random.default_rng(2)

    def make(n):
        doomed = rng.random(n) < 0.5
        state = rng.normal(size=(n, 12, 3))
        state[:, 4:, 0] += np.where(doomed, 3.0, -3.0)[:, None]
        label = np.ones((n, 12), np.int8)
        label[doomed, 8:] = -1
        return _traj(label, np.full(n, 12), state)

    fit, score = make(200), make(200)
    feat = lambda traj, idx, t: np.asarray(traj.state)[idx, t]
    oracle = lambda traj, idx, t: np.asarray(traj.state)[idx, t, 0]
    rows = foresight_curve(range(11), fit, score, probes={"state": feat}, scores={"x0": oracle, "minus": lambda *a: -oracle(*a)})
    by_t = {r["t"]: r for r in rows}
    assert sorted(by_t) == list(range(8))                  # from t = 8 every doomed trajectory has failed
    for t in range(4):
        assert abs(by_t[t]["auroc"]["state"] - 0.5) < 0.12
    for t in range(4, 8):
        assert by_t[t]["auroc"]["state"] > 0.99 and by_t[t]["auroc"]["x0"] > 0.99
        assert by_t[t]["auroc"]["minus"] < 0.01             # a read-out of the right sign, inverted
    assert by_t[5]["scored"] == 200 and 0.35 < by_t[5]["doomed_share"] < 0.65
    # the probe is fitted on fit_traj and scored on score_traj: a fit set with the sign flipped inverts it
    flipped = make(200)
    flipped.state[:, 4:, 0] *= -1.0
    rows = foresight_curve([5], flipped, score, probes={"state": feat}, min_fit=6)
    assert rows[0]["auroc"]["state"] < 0.01
    # too few alive fitting trajectories: the step is left out; a one-class fit set gives NaN
    assert foresight_curve([5], fit.select(np.arange(5)), score, probes={"state": feat}) == []
    d_fit = np.asarray(fit.label)[:, -1] < 0
    one_class = fit.select(np.nonzero(~d_fit)[0])
    assert np.isnan(foresight_curve([5], one_class, score, probes={"state": feat})[0]["auroc"]["state"])


def test_intervention_lead_by_hand():
    label = np.ones((3, 8), np.int8)
    label[0, 6:] = -1                         # doomed, fails at 6
    label[1, 3:] = -1                         # doomed, fails at 3
    traj = _traj(label, np.array([8, 8, 5]), np.zeros((3, 8, 1)))   # trajectory 2 future-safe, length 5
    q = np.ones((3, 8))
    q[0, 4] = 0.05                            # caught 2 steps ahead (the failure step itself does not count)
    q[1, 3:] = -1.0                           # below delta only from the failure on: missed
    q[2, 4] = -1.0                            # the last valid step has no transition: no alarm
    r = intervention_lead(q, 0.1, traj)
    assert (r["doomed"], r["future_safe"], r["caught"], r["leads"], r["lead_median"]) == (2, 1, 0.5, [2], 2.0)
    assert r["false_alarm"] == 0.0 and np.isnan(r["false_alarm_step_median"])
    q[2, 1] = 0.1                             # q <= delta intervenes (allow needs q > delta)
    r = intervention_lead(q, 0.1, traj)
    assert r["false_alarm"] == 1.0 and r["false_alarm_step_median"] == 1.0
    with pytest.raises(ValueError, match="shape"):
        intervention_lead(q[:, :4], 0.1, traj)
