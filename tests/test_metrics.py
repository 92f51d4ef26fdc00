import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from unisafe_jax.metrics import auroc, binary_classification, mean_std


def test_confusion_counts_by_hand():
    pred = np.array([True, True, False, False, True])
    true = np.array([True, False, False, True, True])
    m = binary_classification(pred, true)
    assert (m["tp"], m["fp"], m["tn"], m["fn"]) == (2, 1, 1, 1)
    assert m["tpr"] == pytest.approx(2 / 3) and m["tnr"] == pytest.approx(1 / 2)
    assert m["fpr"] == pytest.approx(1 / 2) and m["precision"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3)
    assert m["balanced_accuracy"] == pytest.approx(0.5 * (2 / 3 + 1 / 2))


def test_empty_class_gives_nan_not_a_number_that_looks_fine():
    m = binary_classification(np.array([True, True]), np.array([True, True]))
    assert np.isnan(m["tnr"]) and np.isnan(m["fpr"])


def test_classification_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        binary_classification(np.array([True]), np.array([True, False]))
    with pytest.raises(TypeError, match="boolean"):
        binary_classification(np.array([1, 0]), np.array([True, False]))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 5), min_size=1, max_size=12),
       st.lists(st.integers(0, 5), min_size=1, max_size=12))
def test_auroc_matches_pairwise_definition(neg, pos):
    # independent reference: the probability that a random positive outranks a random negative
    ref = np.mean([[1.0 if p > n else 0.5 if p == n else 0.0 for n in neg] for p in pos])
    assert auroc(neg, pos) == pytest.approx(ref)


def test_auroc_rejects_nan_and_empty():
    with pytest.raises(ValueError):
        auroc([], [1.0])
    with pytest.raises(ValueError, match="NaN"):
        auroc([np.nan], [1.0])


def test_mean_std():
    out = mean_std([{"a": 1.0, "b": "x"}, {"a": 3.0, "b": "y"}])
    assert out == {"a": {"mean": 2.0, "std": 1.0, "n": 2}}


def test_r_squared_is_the_squared_correlation_of_a_least_squares_line_and_nan_on_a_constant():
    """Independent reference: for the least-squares line with intercept, R^2 = corr(x, y)^2."""
    from unisafe_jax.metrics import r_squared

    rng = np.random.default_rng(0)
    x = rng.normal(size=200)
    y = 2.0 * x + rng.normal(size=200)
    slope, icpt = np.polyfit(x, y, 1)
    assert r_squared(slope * x + icpt, y) == pytest.approx(np.corrcoef(x, y)[0, 1] ** 2, rel=1e-9)
    cols = r_squared(np.stack([slope * x + icpt, np.zeros(200)], 1), np.stack([y, np.ones(200)], 1))
    assert cols[0] == pytest.approx(np.corrcoef(x, y)[0, 1] ** 2) and np.isnan(cols[1])
    with pytest.raises(ValueError, match="must be equal"):
        r_squared(np.zeros(3), np.zeros(4))


def test_ridge_fit_is_least_squares_at_zero_penalty_and_shrinks_to_the_mean():
    """Against numpy's least squares (an independent solver): with ridge 0 the fit is the OLS line;
    a huge penalty leaves only the unpenalised bias, i.e. the targets' mean; bad shapes are named."""
    from unisafe_jax.metrics import ridge_fit

    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, 5)) * np.array([1.0, 10.0, 0.1, 3.0, 1.0]) + 2.0
    y = np.stack([x @ rng.normal(size=5) + 1.5, np.sin(x[:, 0])], 1) + 0.1 * rng.normal(size=(200, 2))
    xt = rng.normal(size=(30, 5))
    a = np.concatenate([x, np.ones((200, 1))], 1)
    w, *_ = np.linalg.lstsq(a, y, rcond=None)
    np.testing.assert_allclose(ridge_fit(x, y, 0.0)(xt), np.concatenate([xt, np.ones((30, 1))], 1) @ w,
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ridge_fit(x, y, 1e9)(xt), np.broadcast_to(y.mean(0), (30, 2)), atol=1e-5)
    # a moderate penalty: least squares on the standardised design with sqrt(ridge * n) I rows appended
    # (the data-augmentation form of ridge; the bias column is zero there, so it is not penalised)
    lam = 0.3
    mu, sd = x.mean(0), x.std(0) + 1e-6
    design = lambda v: np.concatenate([(v - mu) / sd, np.ones((len(v), 1))], 1)
    aug = np.concatenate([design(x), np.concatenate([np.sqrt(lam * 200) * np.eye(5), np.zeros((5, 1))], 1)])
    w_aug, *_ = np.linalg.lstsq(aug, np.concatenate([y, np.zeros((5, 2))]), rcond=None)
    np.testing.assert_allclose(ridge_fit(x, y, lam)(xt), design(xt) @ w_aug, rtol=1e-8, atol=1e-8)
    assert ridge_fit(x, y[:, 0], 0.0)(xt).shape == (30,)
    with pytest.raises(ValueError, match="same n"):
        ridge_fit(x, y[:10])
    with pytest.raises(ValueError, match=r"\(m, 5\)"):
        ridge_fit(x, y)(xt[:, :3])
    with pytest.raises(ValueError, match="ridge must be"):
        ridge_fit(x, y, -1.0)
