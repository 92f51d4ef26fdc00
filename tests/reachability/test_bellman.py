import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from unisafe_jax.reachability.bellman import augmented_margin, ood_margin, safety_target, score_scale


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


def test_augmented_margin_linear_is_the_papers_equation():
    l_z = jnp.array([0.5, 0.5, -0.3, 0.5])
    u = jnp.array([1.0, 4.0, 1.0, 2.5])
    eps, kappa = 3.0, 0.5
    m = augmented_margin(l_z, u, eps, kappa, form="linear")
    # kappa (eps - u) = 1.0, -0.5, 1.0, 0.25
    np.testing.assert_allclose(np.asarray(m), [0.5, -0.5, -0.3, 0.25], atol=1e-6)
    # with a score scale s: kappa (eps - u) / s
    m = augmented_margin(l_z, u, eps, kappa, scale=0.5, form="linear")
    np.testing.assert_allclose(np.asarray(m), [0.5, -1.0, -0.3, 0.5], atol=1e-6)


def test_augmented_margin_saturating_and_step():
    l_z = jnp.full((5,), 0.9)
    u = jnp.array([-100.0, 2.9, 3.0, 3.05, 100.0])
    m = augmented_margin(l_z, u, 3.0, 1.0, scale=0.1)          # default: saturating
    np.testing.assert_allclose(np.asarray(m), [0.9, 0.9, 0.0, -0.5, -1.0], atol=1e-5)
    m = augmented_margin(l_z, u, 3.0, 1.0, scale=0.1, form="step")  # the authors': -kappa above eps
    np.testing.assert_allclose(np.asarray(m), [0.9, 0.9, 0.9, -1.0, -1.0], atol=1e-6)
    with pytest.raises(ValueError, match="form"):
        ood_margin(u, 3.0, 1.0, 1.0, form="cubic")


def test_augmented_margin_mask_switches_ood_off():
    l_z = jnp.array([0.5, 0.5])
    u = jnp.array([10.0, 10.0])
    m = augmented_margin(l_z, u, 3.0, 2.0, ood_mask=jnp.array([True, False]), form="linear")
    np.testing.assert_allclose(np.asarray(m), [-14.0, 0.5])
    m = augmented_margin(l_z, u, 3.0, 2.0, ood_mask=jnp.array([True, False]))
    np.testing.assert_allclose(np.asarray(m), [-2.0, 0.5])


@pytest.mark.parametrize("form", ["saturating", "linear", "step"])
def test_nan_uncertainty_is_ood(form):
    m = augmented_margin(jnp.array([0.9]), jnp.array([jnp.nan]), 0.0, 2.0, form=form)
    assert float(m[0]) == -2.0  # NaN uncertainty is OOD (-kappa), never safe


def test_score_scale_is_robust_and_scales():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 0.2, 20000)
    assert score_scale(x) == pytest.approx(0.2, rel=0.03)          # IQR / 1.349 of a Gaussian = sigma
    x_out = np.concatenate([x, [1e6, np.nan, np.inf]])              # outliers and non-finite scores ignored
    assert score_scale(x_out) == pytest.approx(0.2, rel=0.03)
    assert score_scale(1000.0 * x) == pytest.approx(1000.0 * score_scale(x), rel=1e-9)
    assert score_scale(np.full(10, 4.0)) > 0                        # constant scores: a positive floor
    with pytest.raises(ValueError, match="no finite"):
        score_scale([np.nan])


@settings(max_examples=30, deadline=None)
@given(c=st.floats(1e-3, 1e4), seed=st.integers(0, 1000), form=st.sampled_from(["saturating", "linear", "step"]))
def test_margin_is_scale_free(c, seed, form):
    """Multiplying every score and eps by c leaves the margin (hence V and its sign) unchanged, once the
    OOD term is in units of the method's score scale -- not so for a fixed kappa (the old rule)."""
    rng = np.random.default_rng(seed)
    cal = rng.lognormal(0.0, 1.0, 400)                 # ID calibration scores
    eps = float(np.quantile(cal, 0.95))
    u = rng.lognormal(0.5, 1.2, 64)                    # scores of imagined transitions
    l_z = jnp.asarray(rng.uniform(-1, 1, 64), jnp.float32)
    m1 = augmented_margin(l_z, jnp.asarray(u, jnp.float32), eps, 1.0, scale=score_scale(cal), form=form)
    m2 = augmented_margin(l_z, jnp.asarray(c * u, jnp.float32), c * eps, 1.0, scale=score_scale(c * cal), form=form)
    np.testing.assert_allclose(np.asarray(m1), np.asarray(m2), atol=2e-4)
    np.testing.assert_array_equal(np.sign(np.asarray(m1)), np.sign(np.asarray(m2)))


def test_wide_form_keeps_a_gradient_off_the_data():
    """'wide' (SAC's default, issue 30): linear down to -WIDE_FLOOR kappa, so u a few score scales above
    eps still moves the margin (d margin / d u = -kappa / s), where 'saturating' is flat at -kappa."""
    import jax

    from unisafe_jax.reachability.bellman import WIDE_FLOOR
    from unisafe_jax.reachability.api import ReachabilityConfig, ood_form_for

    eps, kappa, s = 1.0, 2.0, 0.5
    u = jnp.array([0.0, 1.2, 2.0, 3.0, 9.0])
    wide = np.asarray(ood_margin(u, eps, kappa, s, "wide"))
    np.testing.assert_allclose(wide, kappa * np.clip((eps - np.asarray(u)) / s, -WIDE_FLOOR, 1.0), rtol=1e-6)
    for form, want in (("wide", [-kappa / s] * 3), ("saturating", [0.0] * 3)):
        g = jax.vmap(jax.grad(lambda x: ood_margin(x, eps, kappa, s, form)))(jnp.array([2.3, 2.8, 3.3]))
        np.testing.assert_allclose(np.asarray(g), want, atol=1e-6)
    assert wide[-1] == pytest.approx(-WIDE_FLOOR * kappa)
    assert ood_form_for(ReachabilityConfig(), discrete=False) == "wide"
    assert ood_form_for(ReachabilityConfig(), discrete=True) == "saturating"
    assert ood_form_for(ReachabilityConfig(ood_form="step"), discrete=False) == "step"
