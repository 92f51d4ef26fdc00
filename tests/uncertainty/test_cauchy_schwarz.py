"""Pairwise Cauchy-Schwarz divergence: against numerical integration, and its properties."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from unisafe_jax.uncertainty.jrd import jrd as signed_jrd
from unisafe_jax.uncertainty.cauchy_schwarz import (log_pairwise_cs, log_pairwise_cs_from_logvar,
                                                    pairwise_cs_from_logvar)


_trapz = getattr(np, "trapezoid", None) or np.trapz


def _cs_quadrature_1d(m1, v1, m2, v2):
    """-log(int pq / sqrt(int p^2 int q^2)) by the trapezoid rule on a fine grid."""
    s = np.sqrt(max(v1, v2))
    x = np.linspace(min(m1, m2) - 12 * s, max(m1, m2) + 12 * s, 400_001)
    p = np.exp(-0.5 * (x - m1) ** 2 / v1) / np.sqrt(2 * np.pi * v1)
    q = np.exp(-0.5 * (x - m2) ** 2 / v2) / np.sqrt(2 * np.pi * v2)
    return -np.log(_trapz(p * q, x)) + 0.5 * np.log(_trapz(p * p, x)) + 0.5 * np.log(_trapz(q * q, x))


@pytest.mark.parametrize("m1,v1,m2,v2", [(0.0, 1.0, 0.0, 1.0), (0.0, 1.0, 1.5, 1.0), (0.3, 0.2, -0.4, 2.5),
                                         (0.0, 1e-2, 0.0, 1.0)])
def test_pair_divergence_matches_quadrature(m1, v1, m2, v2):
    mean = jnp.array([[m1], [m2]])
    logvar = jnp.log(jnp.array([[v1], [v2]]))
    got = float(pairwise_cs_from_logvar(mean, logvar)[0])
    assert got == pytest.approx(_cs_quadrature_1d(m1, v1, m2, v2), rel=1e-4, abs=1e-6)


def test_diagonal_dims_add_and_smooth_min():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(4, 3, 5))
    logvar = rng.normal(size=(4, 3, 5))
    b = np.asarray(pairwise_cs_from_logvar(mean, logvar))          # (4, 3 pairs)
    per_dim = sum(np.asarray(pairwise_cs_from_logvar(mean[..., d:d + 1], logvar[..., d:d + 1])) for d in range(5))
    np.testing.assert_allclose(b, per_dim, rtol=1e-5)                # independent dims: divergences add
    s = -np.log(np.mean(np.exp(-b), -1))
    np.testing.assert_allclose(np.asarray(log_pairwise_cs_from_logvar(mean, logvar)), np.log(s), rtol=1e-5)
    assert np.all(s <= b.mean(-1) + 1e-9) and np.all(s >= b.min(-1) - 1e-9)   # between min and mean


def test_identical_members_and_k1_and_floor():
    mean = jnp.ones((2, 4, 8))
    var = jnp.full((2, 4, 8), 3.0)
    np.testing.assert_allclose(log_pairwise_cs(mean, var), np.log(1e-6))    # all B_ij = 0 -> floor
    np.testing.assert_allclose(log_pairwise_cs(mean[:, :1], var[:, :1]), np.log(1e-6))
    with pytest.raises(ValueError, match="floor"):
        log_pairwise_cs(mean, var, floor=0.0)
    with pytest.raises(ValueError, match="shape"):
        log_pairwise_cs(mean, var[..., :3])


def test_does_not_saturate_where_jrd_does():
    """Members pushed apart: JRD stops at log K, the pairwise score keeps growing."""
    base = np.zeros((3, 64))
    offs = np.array([[0.0], [1.0], [2.0]])
    var = np.full((3, 64), 1e-2)
    js, cs = [], []
    for scale in (1.0, 4.0, 16.0):
        m = jnp.asarray(base + scale * offs)
        js.append(float(signed_jrd(m, var)))
        cs.append(float(log_pairwise_cs(m, var)))
    assert js[1] == pytest.approx(np.log(3), rel=1e-4) and js[2] == pytest.approx(np.log(3), rel=1e-4)
    assert cs[0] < cs[1] < cs[2]


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 5), st.integers(1, 6), st.integers(0, 10_000))
def test_symmetric_nonnegative_and_noise_free(k, d, seed):
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(k, d))
    logvar = rng.uniform(-3, 3, size=(k, d))
    b = np.asarray(pairwise_cs_from_logvar(mean, logvar))
    assert np.all(b >= -1e-6)
    rev = np.asarray(pairwise_cs_from_logvar(mean[::-1], logvar[::-1]))   # order of members reversed
    np.testing.assert_allclose(np.sort(b), np.sort(rev), rtol=1e-5, atol=1e-6)
    # aleatoric noise alone is not uncertainty: equal means and equal (large) variances give zero
    same = np.asarray(pairwise_cs_from_logvar(np.repeat(mean[:1], k, 0), np.repeat(logvar[:1] + 5, k, 0)))
    np.testing.assert_allclose(same, 0.0, atol=1e-5)
