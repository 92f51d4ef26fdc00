import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.reachability.conservative import (cql_penalty_continuous, cql_penalty_discrete,
                                                   get_variant, select_value_threshold)


def test_cql_discrete_hand_example():
    q = jnp.array([[0.0, np.log(3.0)], [1.0, 1.0]])
    a = jnp.array([0, 1])
    # row 0: log(1 + 3) - 0 ; row 1: log(2 e) - 1 = log 2
    expected = 0.5 * (np.log(4.0) + np.log(2.0))
    np.testing.assert_allclose(float(cql_penalty_discrete(q, a)), expected, rtol=1e-6)


def test_cql_discrete_zero_only_when_data_action_dominates():
    q = jnp.array([[10.0, -10.0, -10.0]])
    assert float(cql_penalty_discrete(q, jnp.array([0]))) < 1e-6
    assert float(cql_penalty_discrete(q, jnp.array([1]))) > 19.0


def test_cql_continuous_matches_integral():
    # Q(a) = a on [-1, 1]: log int exp(a) da = log(e - 1/e); Monte Carlo with uniform actions
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, size=(20000, 1))
    q_u = jnp.asarray(a)                    # (N, B=1)
    q_data = jnp.array([0.25])
    pen = float(cql_penalty_continuous(q_u, q_data, action_dim=1))
    np.testing.assert_allclose(pen, np.log(np.e - 1 / np.e) - 0.25, atol=0.01)


def test_select_value_threshold():
    v = [-0.5, -0.1, 0.2, 0.3, 0.6, 0.9]
    safe = [False, False, False, True, True, True]
    delta, bacc = select_value_threshold(v, safe)
    assert 0.2 < delta < 0.3 and bacc == 1.0
    # a mixed case: best split keeps 2/3 + 3/3
    delta, bacc = select_value_threshold([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [False, True, False, True, True, True])
    assert bacc == pytest.approx(max(0.5 * (4 / 4 + 1 / 2), 0.5 * (3 / 4 + 2 / 2)))
    with pytest.raises(ValueError, match="both classes"):
        select_value_threshold([0.1, 0.2], [True, True])


def test_variants():
    assert get_variant("unisafe").use_ood and get_variant("unisafe").use_lz
    assert not get_variant("latentsafe").use_ood
    assert not get_variant("cql").imagination and get_variant("combo").imagination
    with pytest.raises(ValueError, match="unknown variant"):
        get_variant("nope")
