"""Conformal calibration: order statistics, marginal guarantee, Beta conditional coverage, errors."""

import numpy as np
import pytest
from scipy import stats

from unisafe_jax.uncertainty import calibrate_threshold, min_calibration_size, trajectory_scores


def _synthetic(rng, n, t_max=30):
    """Exchangeable trajectories: AR(1) scores around a per-trajectory offset, random lengths."""
    lengths = rng.integers(5, t_max + 1, n)
    offset = rng.normal(0.0, 1.0, (n, 1))
    noise = rng.normal(0.0, 0.5, (n, t_max))
    u = np.empty((n, t_max))
    u[:, 0] = noise[:, 0]
    for t in range(1, t_max):
        u[:, t] = 0.7 * u[:, t - 1] + noise[:, t]
    u = u + offset
    u[np.arange(t_max)[None] >= lengths[:, None]] = np.nan  # padding may hold anything
    return u, lengths


def test_trajectory_quantile_is_inverted_cdf():
    rng = np.random.default_rng(0)
    u, lengths = _synthetic(rng, 50)
    for a in (0.0, 0.05, 0.1, 0.5):
        q = trajectory_scores(u, lengths, a)
        ref = [np.quantile(u[i, :lengths[i]], 1 - a, method="inverted_cdf") for i in range(50)]
        np.testing.assert_array_equal(q, ref)
        frac_above = [np.mean(u[i, :lengths[i]] > q[i]) for i in range(50)]
        assert max(frac_above) <= a + 1e-12
    np.testing.assert_array_equal(trajectory_scores(u, lengths, 0.0), [np.max(u[i, :lengths[i]]) for i in range(50)])


def test_threshold_is_the_kth_order_statistic():
    rng = np.random.default_rng(1)
    u, lengths = _synthetic(rng, 99)
    eps, rep = calibrate_threshold(u, lengths, 0.05, 0.05)
    q = np.sort(trajectory_scores(u, lengths, 0.05))
    assert rep["order_statistic"] == 95  # ceil(0.95 * 100)
    assert eps == q[94]
    assert rep["beta_l"] == 5 == int(np.floor(100 * 0.05))
    assert rep["coverage_mean"] == pytest.approx(95 / 100)
    assert rep["coverage_q05"] == pytest.approx(stats.beta(95, 5).ppf(0.05))


def test_marginal_and_conditional_coverage():
    rng = np.random.default_rng(2)
    n, alpha_cal, alpha_trans, reps = 60, 0.1, 0.05, 1500
    # a large pool estimates the CDF F of the trajectory score; coverage of eps is F(eps)
    pool_u, pool_len = _synthetic(rng, 100_000)
    pool = np.sort(trajectory_scores(pool_u, pool_len, alpha_trans))
    cover = np.empty(reps)
    for r in range(reps):
        u, lengths = _synthetic(rng, n)
        eps, rep = calibrate_threshold(u, lengths, alpha_trans, alpha_cal)
        cover[r] = np.searchsorted(pool, eps, side="right") / pool.size
    l = int(np.floor((n + 1) * alpha_cal))
    beta = stats.beta(n + 1 - l, l)
    miscover = 1 - cover.mean()
    se = np.sqrt(alpha_cal * (1 - alpha_cal) / (reps * n)) + cover.std() / np.sqrt(reps)
    assert miscover <= alpha_cal + 3 * se
    assert miscover == pytest.approx(1 - beta.mean(), abs=3 * se)  # 1 - k/(N+1) exactly
    assert stats.kstest(cover, beta.cdf).pvalue > 1e-3
    assert np.quantile(cover, 0.05) == pytest.approx(beta.ppf(0.05), abs=0.01)


def test_too_small_calibration_set_names_minimum():
    assert min_calibration_size(0.05) == 19
    assert min_calibration_size(0.1) == 9
    u = np.random.default_rng(0).normal(size=(18, 10))
    with pytest.raises(ValueError, match="at least N=19"):
        calibrate_threshold(u, np.full(18, 10), 0.05, 0.05)
    calibrate_threshold(np.random.default_rng(0).normal(size=(19, 10)), np.full(19, 10), 0.05, 0.05)


def test_bad_inputs():
    u = np.random.default_rng(0).normal(size=(30, 10))
    lengths = np.full(30, 10)
    with pytest.raises(ValueError, match="NaN"):
        bad = u.copy(); bad[3, 4] = np.nan
        calibrate_threshold(bad, lengths, 0.05, 0.05)
    with pytest.raises(ValueError, match=r"lengths must have shape"):
        calibrate_threshold(u, lengths[:5], 0.05, 0.05)
    with pytest.raises(ValueError, match=r"\(N, T\)"):
        calibrate_threshold(u[0], lengths, 0.05, 0.05)
    with pytest.raises(ValueError, match=r"lengths must lie in \[1, T=10\]"):
        calibrate_threshold(u, np.full(30, 11), 0.05, 0.05)
    with pytest.raises(ValueError, match="alpha_cal"):
        calibrate_threshold(u, lengths, 0.05, 1.5)
    with pytest.raises(ValueError, match="alpha_trans"):
        calibrate_threshold(u, lengths, -0.1, 0.05)


def test_window_max_matches_a_loop_and_cuts_at_the_end():
    from unisafe_jax.uncertainty.conformal import window_max

    rng = np.random.default_rng(4)
    u, lengths = _synthetic(rng, 40)
    for w in (1, 2, 7, 30, 100):
        got = window_max(u, lengths, w)
        for i in range(40):
            n = lengths[i]
            ref = [np.max(u[i, t:min(t + w, n)]) for t in range(n)]
            np.testing.assert_array_equal(got[i, :n], ref)
            assert np.all(np.isnan(got[i, n:]))
    for bad in (0, 1.5, -3):
        with pytest.raises(ValueError, match="window"):
            window_max(u, lengths, bad)


def test_window_calibration_bounds_the_share_of_windows_crossing():
    """With window W the guarantee is about W-step windows: on fresh exchangeable ID trajectories the
    share of trajectories with more than alpha_trans of their windows crossing eps_hat is <= alpha_cal
    (Monte Carlo), while the per-transition eps_hat lets far more windows cross; W = 1 is the paper's."""
    from unisafe_jax.uncertainty.conformal import window_max

    rng = np.random.default_rng(5)

    def iid(n):                  # nearly i.i.d. steps: a small per-trajectory offset, lengths 40-80
        lengths = rng.integers(40, 81, n)
        u = rng.normal(0.0, 0.2, (n, 1)) + rng.normal(0.0, 1.0, (n, 80))
        u[np.arange(80)[None] >= lengths[:, None]] = np.nan
        return u, lengths

    u, lengths = iid(200)
    eps1, rep1 = calibrate_threshold(u, lengths, 0.05, 0.05)
    assert (eps1, rep1["window"]) == (calibrate_threshold(u, lengths, 0.05, 0.05, window=1)[0], 1)
    eps10, rep10 = calibrate_threshold(u, lengths, 0.05, 0.05, window=10)
    assert rep10["window"] == 10 and eps10 > eps1
    fresh_u, fresh_len = iid(20_000)
    wm = window_max(fresh_u, fresh_len, 10)

    def share_bad(eps):          # trajectories with more than alpha_trans of their windows above eps
        frac = [np.mean(wm[i, :fresh_len[i]] > eps) for i in range(fresh_len.size)]
        return np.mean(np.asarray(frac) > 0.05)

    assert share_bad(eps10) <= 0.05 + 3 * np.sqrt(0.05 * 0.95 / 200)
    assert share_bad(eps1) > 2 * share_bad(eps10)


def test_uncertainty_config_checks_the_calibration_window():
    from unisafe_jax.uncertainty import UncertaintyConfig

    assert UncertaintyConfig().calibration_window == 1
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="calibration_window"):
            UncertaintyConfig(calibration_window=bad)


def test_evaluate_ood_scores_trajectories_with_the_calibrations_window():
    """The ID trajectory FPR uses the nonconformity eps_hat was calibrated with: with a recorded window
    W, the (1 - alpha_trans) quantile of each trajectory's W-step window maxima (loop reference)."""
    from unisafe_jax.uncertainty import Uncertainty
    from unisafe_jax.uncertainty.api import evaluate_ood

    rng = np.random.default_rng(6)
    u, lengths = _synthetic(rng, 80)
    eps = float(np.nanquantile(u, 0.9))
    for w in (1, 8):
        unc = Uncertainty("pairwise_cs", None, None, epsilon_hat=eps, report={"calibration": {"window": w}})
        got = evaluate_ood(unc, (u, lengths), alpha_trans=0.05)["id_eval"]["trajectory_fpr_id"]
        ref = np.mean([np.quantile([np.max(u[i, t:min(t + w, n)]) for t in range(n)], 0.95, method="inverted_cdf") > eps
                       for i, n in enumerate(lengths)])
        assert got == pytest.approx(ref)
    assert evaluate_ood(Uncertainty("pairwise_cs", None, None, epsilon_hat=eps), (u, lengths))["id_eval"][
        "trajectory_fpr_id"] < got        # no recorded window: per transition (fewer trajectories above)
