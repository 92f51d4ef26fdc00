"""JRD against Monte Carlo Renyi entropies, and its invariances (float32 and float64 paths)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.special import logsumexp

import jax.numpy as jnp

from unisafe_jax.uncertainty import jrd, log_jrd, log_jrd_from_logvar


def _log_gauss(x, m, v):
    """log N(x; m, diag v): x (n, d), m, v (d,) -> (n,)."""
    return -0.5 * np.sum(np.log(2 * np.pi * v) + (x - m) ** 2 / v, axis=-1)


def _mc_jrd(mean, var, n, rng):
    """Independent Monte Carlo estimate: H2(p) = -log E_p[p(x)] for the mixture and each member."""
    k, d = mean.shape
    comp = rng.integers(0, k, n)
    x = mean[comp] + np.sqrt(var[comp]) * rng.standard_normal((n, d))
    log_mix = logsumexp(np.stack([_log_gauss(x, mean[i], var[i]) for i in range(k)]), axis=0) - np.log(k)
    h_mix = -logsumexp(log_mix) + np.log(n)
    h_comp = []
    for i in range(k):
        xi = mean[i] + np.sqrt(var[i]) * rng.standard_normal((n // k, d))
        h_comp.append(-logsumexp(_log_gauss(xi, mean[i], var[i])) + np.log(n // k))
    return h_mix - np.mean(h_comp)


@pytest.mark.parametrize("seed,k,d", [(0, 3, 2), (1, 5, 4), (2, 4, 8)])
def test_matches_monte_carlo(seed, k, d):
    rng = np.random.default_rng(seed)
    mean = rng.normal(0.0, 2.0, (k, d))
    var = np.exp(rng.uniform(np.log(0.3), np.log(2.0), (k, d)))
    closed = float(jrd(jnp.asarray(mean, jnp.float32), jnp.asarray(var, jnp.float32)))
    mc = _mc_jrd(mean, var, 400_000, rng)
    assert abs(closed) > 0.3  # a case where a 2% relative check means something
    assert abs(closed - mc) <= 0.02 * abs(mc), (closed, mc)


def test_negative_case_matches_monte_carlo():
    # equal means, very different variances: quadratic-Renyi JRD is negative (documented)
    mean = np.zeros((2, 1))
    var = np.array([[0.01], [1.0]])
    closed = float(jrd(mean, var))
    mc = _mc_jrd(mean, var, 400_000, np.random.default_rng(3))
    assert closed < 0
    assert abs(closed - mc) <= 0.02 * abs(mc)
    assert float(log_jrd(mean, var)) == pytest.approx(np.log(1e-6), rel=1e-6)
    assert float(log_jrd(mean, var, negative="abs")) == pytest.approx(np.log(-closed), rel=1e-5)
    with pytest.raises(ValueError, match="negative"):
        log_jrd(mean, var, negative="clip")


def test_identical_members_give_zero_and_floor():
    rng = np.random.default_rng(0)
    m = np.broadcast_to(rng.normal(size=(1, 64)), (5, 64)).astype(np.float32)
    v = np.broadcast_to(np.exp(rng.normal(size=(1, 64))), (5, 64)).astype(np.float32)
    assert abs(float(jrd(m, v))) < 1e-7
    assert float(log_jrd(m, v)) == pytest.approx(np.log(1e-6), rel=1e-6)
    assert float(log_jrd(m, v, floor=1e-20)) == pytest.approx(np.log(1e-20), rel=1e-6)


def test_small_jrd_relative_accuracy():
    # tiny mean spread: JRD ~ 1e-5 must keep its relative accuracy in float32 (log1p branch)
    rng = np.random.default_rng(1)
    m = rng.normal(size=(5, 512)) * 1e-4
    v = np.ones((5, 512))
    # shared covariance: closed form reduces to -log mean_ij exp(-|dm|^2 / 4)
    d2 = np.sum((m[:, None] - m[None]) ** 2, -1)
    ref = -np.log(np.mean(np.exp(-d2 / 4.0)))
    got = float(jrd(m.astype(np.float32), v.astype(np.float32)))
    assert ref < 1e-4
    assert got == pytest.approx(ref, rel=1e-3)


def test_float32_finite_extreme_variances():
    rng = np.random.default_rng(2)
    k, d = 5, 512
    m = rng.normal(size=(3, k, d)).astype(np.float32)
    for lv in (-40.0, -20.0, 2.0, 40.0):  # var from e^-40 to e^40
        s = (lv + 0.5 * rng.normal(size=(3, k, d))).astype(np.float32)
        v = np.exp(s.astype(np.float64)).astype(np.float32)
        for out in (log_jrd(m, v), log_jrd_from_logvar(m, s), jrd(m, v)):
            assert np.all(np.isfinite(np.asarray(out))), lv
    # tiny variances with distinct means: huge divergence, still finite and ordered
    # JRD saturates at log K for disjoint members with a shared covariance
    close = 1e-3 * m[0]
    sat = float(jrd(close, np.full((k, d), np.exp(-40.0), np.float32)))
    assert sat == pytest.approx(np.log(k), rel=1e-5)
    assert float(log_jrd(close, np.ones((k, d), np.float32))) < np.log(np.log(k)) - 1


def test_batch_shapes_and_errors():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(7, 3, 5, 8)).astype(np.float32)  # samples x actions x K x D
    v = np.exp(rng.normal(size=m.shape)).astype(np.float32)
    out = np.asarray(log_jrd(m, v))
    assert out.shape == (7, 3)
    np.testing.assert_allclose(out[2, 1], float(log_jrd(m[2, 1], v[2, 1])), rtol=1e-5)
    with pytest.raises(ValueError, match="shape"):
        log_jrd(m, v[..., :4])
    with pytest.raises(ValueError, match=r"\(\.\.\., K, D\)"):
        log_jrd(np.zeros(3), np.ones(3))


_arrays = st.integers(0, 2**31 - 1)


@settings(max_examples=15, deadline=None)
@given(seed=_arrays, k=st.sampled_from([2, 5]), d=st.sampled_from([1, 7]), shift=st.floats(-100, 100))
def test_properties(seed, k, d, shift):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(k, d)) * rng.uniform(0.01, 3)
    v = np.exp(rng.normal(size=(k, d)))
    base = float(jrd(m, v))
    perm = rng.permutation(k)
    assert float(jrd(m[perm], v[perm])) == pytest.approx(base, rel=1e-4, abs=1e-6)
    assert float(jrd(m + shift, v)) == pytest.approx(base, rel=1e-3, abs=1e-4)
    # a shared covariance makes JRD non-negative; JRD <= log K always
    v_shared = np.broadcast_to(v[:1], v.shape)
    assert -1e-6 <= float(jrd(m, v_shared)) <= np.log(k) + 1e-5
    assert base <= np.log(k) + 1e-5
    # float64 reference of the textbook formula
    phi = v[:, None] + v[None]
    log_d = -0.5 * np.sum(np.log(2 * np.pi * phi) + (m[:, None] - m[None]) ** 2 / phi, -1)
    ref = -(logsumexp(log_d) - 2 * np.log(k)) + np.mean(np.diag(log_d))
    assert base == pytest.approx(ref, rel=1e-4, abs=1e-5)
