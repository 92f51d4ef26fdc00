import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from unisafe_jax.reachability.bellman import augmented_margin, safety_target


def test_safety_target_hand_values():
    l = jnp.array([0.5, 0.5, -0.2, 0.3])
    v = jnp.array([0.8, 0.1, 0.4, -1.0])
    term = jnp.array([False, False, False, True])
    g = 0.9
    y = safety_target(l, v, g, term)
    # (1-g) l + g min(l, v):  0.05 + 0.45 ; 0.05 + 0.09 ; -0.02 - 0.18 ; terminal -> l
    np.testing.assert_allclose(np.asarray(y), [0.5, 0.14, -0.2, 0.3], atol=1e-6)


def test_safety_target_gamma_limits():
    l, v = jnp.array([0.3, 0.3]), jnp.array([0.1, 0.9])
    np.testing.assert_allclose(np.asarray(safety_target(l, v, 0.0, False)), [0.3, 0.3])
    np.testing.assert_allclose(np.asarray(safety_target(l, v, 1.0, False)), [0.1, 0.3])


def test_safety_target_shape_mismatch():
    with pytest.raises(ValueError, match="differ"):
        safety_target(jnp.zeros(3), jnp.zeros(4), 0.9, False)


@settings(max_examples=25, deadline=None)
@given(l=st.floats(-2, 2), v=st.floats(-2, 2), g=st.floats(0, 1))
def test_safety_target_bounds(l, v, g):
    # the target never exceeds the margin and never falls below min(l, v)
    y = float(safety_target(jnp.array([l]), jnp.array([v]), g, jnp.array([False]))[0])
    assert y <= l + 1e-5 and y >= min(l, v) - 1e-5


def test_augmented_margin_definition():
    l_z = jnp.array([0.5, 0.5, -0.3, 0.5])
    u = jnp.array([1.0, 4.0, 1.0, 2.5])
    eps, kappa = 3.0, 0.5
    m = augmented_margin(l_z, u, eps, kappa)
    # kappa (eps - u) = 1.0, -0.5, 1.0, 0.25
    np.testing.assert_allclose(np.asarray(m), [0.5, -0.5, -0.3, 0.25], atol=1e-6)


def test_augmented_margin_mask_switches_ood_off():
    l_z = jnp.array([0.5, 0.5])
    u = jnp.array([10.0, 10.0])
    m = augmented_margin(l_z, u, 3.0, 2.0, ood_mask=jnp.array([True, False]))
    np.testing.assert_allclose(np.asarray(m), [-14.0, 0.5])


def test_augmented_margin_clip_and_nan():
    l_z = jnp.array([0.9, 0.9, 0.9])
    u = jnp.array([100.0, jnp.nan, -100.0])
    m = augmented_margin(l_z, u, 0.0, 1.0, ood_clip=0.4)
    np.testing.assert_allclose(np.asarray(m), [-0.4, -0.4, 0.4])
    m2 = augmented_margin(l_z, u, 0.0, 2.0)
    assert float(m2[1]) == -2.0  # NaN uncertainty is OOD (-kappa), never safe
