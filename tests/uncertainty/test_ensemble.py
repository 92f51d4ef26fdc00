"""Ensemble: stacking/vmap equals per-member application, NLL recovers noise, resume, errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.uncertainty import (EnsembleConfig, ensemble_apply, init_ensemble, load_ensemble, log_jrd,
                                     save_ensemble, train_ensemble)
from unisafe_jax.uncertainty.ensemble import GaussianMLP, _module

CFG = EnsembleConfig(num_members=4, d_in=2, d_out=1, hidden_mults=(16, 16, 16, 16), lr=3e-3,
                     batch_size=128, num_steps=1200, chunk_steps=400, bootstrap=True)


def _noise_std(x):
    return 0.05 + 0.25 * np.abs(x[:, :1])


def _toy(rng, m):
    x = rng.uniform(-1, 1, (m, 2)).astype(np.float32)
    y = (np.sin(3 * x[:, :1]) + 0.5 * x[:, 1:] + _noise_std(x) * rng.normal(size=(m, 1))).astype(np.float32)
    return x, y


@pytest.fixture(scope="module")
def trained():
    x, y = _toy(np.random.default_rng(0), 6000)
    params, metrics = train_ensemble(CFG, jax.random.PRNGKey(0), x, y, progress=False)
    return params, metrics


def test_paper_architecture_and_flops():
    cfg = EnsembleConfig(num_members=5, d_in=1536 + 7, d_out=512)
    assert cfg.hidden == (1543, 3086, 4629, 1543)
    assert cfg.flops_per_query() / 1e9 == pytest.approx(0.30, abs=0.01)
    p = init_ensemble(dataclasses.replace(cfg, d_in=6, d_out=3), jax.random.PRNGKey(0))
    shapes = [l["kernel"].shape for l in (p.members[f"Dense_{i}"] for i in range(5))]
    assert shapes == [(5, 6, 6), (5, 6, 12), (5, 12, 18), (5, 18, 6), (5, 6, 6)]


def test_vmap_matches_member_loop_and_members_differ():
    cfg = EnsembleConfig(num_members=3, d_in=5, d_out=4)
    p = init_ensemble(cfg, jax.random.PRNGKey(1))
    x = jax.random.normal(jax.random.PRNGKey(2), (7, 5))
    mean, var = ensemble_apply(p, cfg, x)
    assert mean.shape == var.shape == (7, 3, 4)
    for k in range(3):
        pk = jax.tree.map(lambda a: a[k], p.members)
        mk, lk = _module(cfg).apply({"params": pk}, x)
        np.testing.assert_allclose(mean[:, k], mk, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(var[:, k], np.exp(lk), rtol=1e-5)
    assert float(jnp.min(jnp.abs(mean[:, 0] - mean[:, 1]))) > 0  # independent initialisation


def test_members_share_batches_unless_bootstrap():
    """Neither the paper nor the authors' code resamples per member: by default every member trains on
    the same batch (they differ by initialisation); bootstrap=True gives each its own resample."""
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig

    assert EnsembleConfig().bootstrap is False


def test_logvar_clamp():
    cfg = EnsembleConfig(num_members=2, d_in=3, d_out=2, min_logvar=-3.0, max_logvar=1.0)
    p = init_ensemble(cfg, jax.random.PRNGKey(0))
    x = 1e3 * jax.random.normal(jax.random.PRNGKey(1), (50, 3))
    _, var = ensemble_apply(p, cfg, x)
    assert float(jnp.min(jnp.log(var))) >= -3.0 - 1e-5 and float(jnp.max(jnp.log(var))) <= 1.0 + 1e-5


def test_nll_training_recovers_noise(trained):
    params, metrics = trained
    assert metrics["loss_per_chunk"][-1] < metrics["loss_per_chunk"][0]
    x, y = _toy(np.random.default_rng(1), 2000)
    mean, var = ensemble_apply(params, CFG, x)
    std = np.sqrt(np.asarray(var).mean(1))[:, 0]
    true = _noise_std(x)[:, 0]
    inner = np.abs(x[:, 0]) > 0.2  # away from the kink of |x| the net must match the noise
    ratio = np.median(std[inner] / true[inner])
    assert 0.8 < ratio < 1.25, ratio
    resid = (y - np.asarray(mean).mean(1)) / true[:, None]
    assert 0.8 < np.std(resid) < 1.25
    # members differ more far from the data (epistemic), and JRD sees it
    far = np.concatenate([np.full((200, 1), 4.0), np.zeros((200, 1))], 1).astype(np.float32)
    m_far, v_far = ensemble_apply(params, CFG, far)
    assert np.mean(log_jrd(m_far, v_far)) > np.mean(log_jrd(mean, var))


def test_resume_reproduces_uninterrupted_run(tmp_path):
    cfg = dataclasses.replace(CFG, num_members=2, hidden_mults=(4, 4, 4, 4), num_steps=60, chunk_steps=20)
    x, y = _toy(np.random.default_rng(0), 300)
    full, _ = train_ensemble(cfg, jax.random.PRNGKey(3), x, y, progress=False)
    half, m1 = train_ensemble(dataclasses.replace(cfg, num_steps=40), jax.random.PRNGKey(3), x, y,
                              out_dir=tmp_path, progress=False)
    resumed, m2 = train_ensemble(cfg, jax.random.PRNGKey(3), x, y, out_dir=tmp_path, progress=False)
    assert m2["resumed_from_step"] == 40 and m2["steps"] == 60
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(resumed)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    save_ensemble(tmp_path / "saved", resumed, cfg)
    loaded, cfg2 = load_ensemble(tmp_path / "saved")
    assert cfg2 == cfg
    np.testing.assert_array_equal(ensemble_apply(loaded, cfg, x[:5])[0], ensemble_apply(resumed, cfg, x[:5])[0])


def test_bf16_close_to_float32(trained):
    params, _ = trained
    x, _ = _toy(np.random.default_rng(2), 500)
    m32, v32 = ensemble_apply(params, CFG, x)
    cfg16 = dataclasses.replace(CFG, compute_dtype="bfloat16")
    m16, v16 = ensemble_apply(params, cfg16, x)
    assert m16.dtype == jnp.float32
    np.testing.assert_allclose(m16, m32, atol=0.05)
    np.testing.assert_allclose(np.log(v16), np.log(v32), atol=0.2)


def test_bad_inputs():
    x = np.zeros((10, 2), np.float32)
    y = np.zeros((10, 1), np.float32)
    bad = x.copy(); bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        train_ensemble(CFG, jax.random.PRNGKey(0), bad, y, progress=False)
    with pytest.raises(ValueError, match=r"inputs must have shape \(M, d_in=2\)"):
        train_ensemble(CFG, jax.random.PRNGKey(0), x[:, :1], y, progress=False)
    with pytest.raises(ValueError, match="targets must have shape"):
        train_ensemble(CFG, jax.random.PRNGKey(0), x, y[:5], progress=False)
    with pytest.raises(ValueError, match="mask must have shape"):
        train_ensemble(CFG, jax.random.PRNGKey(0), x, y, mask=np.ones(3, bool), progress=False)
    # NaN on a masked-out pair is fine (pairs across episode boundaries)
    mask = np.ones(10, bool); mask[2] = False
    cfg = dataclasses.replace(CFG, num_steps=2, chunk_steps=2, hidden_mults=(2, 2, 2, 2))
    train_ensemble(cfg, jax.random.PRNGKey(0), bad, y, mask=mask, progress=False)
    with pytest.raises(ValueError, match=r"x must have shape \(B, 2\)"):
        ensemble_apply(init_ensemble(CFG, jax.random.PRNGKey(0)), CFG, np.zeros((3, 5)))
    with pytest.raises(ValueError, match="compute_dtype"):
        EnsembleConfig(compute_dtype="float16")


def test_padding_is_exact():
    from unisafe_jax.uncertainty.ensemble import pad_ensemble

    cfg = EnsembleConfig(num_members=3, d_in=13, d_out=4)
    p = init_ensemble(cfg, jax.random.PRNGKey(0))
    p = p.replace(members=jax.tree.map(lambda a: a + 0.1 * jax.random.normal(jax.random.PRNGKey(5), a.shape),
                                       p.members))  # non-trivial LayerNorm scales / biases
    pp, cfg_p = pad_ensemble(p, cfg, 8)
    assert pp.members["Dense_0"]["kernel"].shape == (3, 16, 16)
    assert pp.members["Dense_2"]["kernel"].shape == (3, 32, 40)
    x = jax.random.normal(jax.random.PRNGKey(1), (6, 13))
    m, v = ensemble_apply(p, cfg, x)
    mp, vp = ensemble_apply(pp, cfg_p, x)
    np.testing.assert_allclose(mp, m, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vp, v, rtol=1e-5)


def test_unit_variance_training_fits_means():
    cfg = dataclasses.replace(CFG, num_members=2, hidden_mults=(8, 8, 8, 8), num_steps=300, chunk_steps=300,
                              unit_variance=True)
    x, y = _toy(np.random.default_rng(0), 2000)
    p, m = train_ensemble(cfg, jax.random.PRNGKey(0), x, y, progress=False)
    mean, var = ensemble_apply(p, cfg, x)
    assert np.mean((np.asarray(mean).mean(1) - y) ** 2) < 0.5 * np.var(y)
    # its (untrained) variance head is ignored: every member has the target's own variance, so
    # the members share a covariance and their JRD is >= 0
    out_var = np.broadcast_to(np.square(np.asarray(p.norm["out_std"])), np.shape(var))
    np.testing.assert_allclose(np.asarray(var), out_var, rtol=1e-5)
    from unisafe_jax.uncertainty.jrd import jrd
    assert float(np.min(np.asarray(jrd(mean, var)))) >= 0.0


def test_inference_params_bf16_same_outputs():
    from unisafe_jax.uncertainty.ensemble import inference_params

    cfg = EnsembleConfig(num_members=2, d_in=5, d_out=3, compute_dtype="bfloat16")
    p = init_ensemble(cfg, jax.random.PRNGKey(0))
    q = inference_params(p, cfg)
    assert q.members["Dense_0"]["kernel"].dtype == jnp.bfloat16
    x = jax.random.normal(jax.random.PRNGKey(1), (4, 5))
    np.testing.assert_array_equal(ensemble_apply(q, cfg, x)[0], ensemble_apply(p, cfg, x)[0])


def test_fast_inference_matches_float32_on_trained(trained):
    """Padded-bf16 inference form: shapes padded, kernels bf16, and on the trained ensemble the
    log-JRD ranks inputs like float32 (Spearman > 0.99) within bf16 rounding of the mean/var."""
    from scipy.stats import spearmanr

    from unisafe_jax.uncertainty import fast_inference
    from unisafe_jax.uncertainty.ensemble import ensemble_apply_logvar
    from unisafe_jax.uncertainty.jrd import log_jrd_from_logvar

    params, _ = trained
    fp, fcfg = fast_inference(params, CFG, multiple=64)
    assert fcfg.compute_dtype == "bfloat16" and fcfg.pad_multiple == 64
    assert fp.members["Dense_0"]["kernel"].shape == (CFG.num_members, 64, 64)
    assert fp.members["Dense_0"]["kernel"].dtype == jnp.bfloat16
    x = np.concatenate([_toy(np.random.default_rng(3), 400)[0], 3 * _toy(np.random.default_rng(4), 100)[0]])
    ref = np.asarray(log_jrd_from_logvar(*ensemble_apply_logvar(params, CFG, x)))
    got = np.asarray(log_jrd_from_logvar(*ensemble_apply_logvar(fp, fcfg, x)))
    assert spearmanr(got, ref).statistic > 0.99
    assert np.median(np.abs(got - ref)) < 0.1
    with pytest.raises(ValueError, match="dtype must be one of"):
        fast_inference(params, CFG, dtype="float16")


def test_padded_training_data_are_never_drawn(monkeypatch):
    """Training pairs are padded to a power of two (one compilation for data of similar size); the
    padding rows are never sampled, so the fit is the one of the valid rows. The padded *targets* are
    made wild here (1e3, where the trainer's copies of row 0 would be harmless): measured, a trainer
    that samples all 2048 rows fits this linear map with an error of 1.1-1.3 x mean |y| (2 seeds), the
    real one 0.04-0.05."""
    from unisafe_jax.uncertainty import ensemble as E
    from unisafe_jax.uncertainty.ensemble import pad_rows

    x = np.arange(10, dtype=np.float32)[:, None]
    px, m = pad_rows(x, minimum=16)
    assert px.shape == (16, 1) and m == 10 and np.all(px[10:] == x[0])
    assert pad_rows(np.zeros((1024, 2)), minimum=16)[0].shape == (1024, 2)

    def wild(a, minimum=1024):
        p, n = pad_rows(a, minimum)
        return (np.concatenate([p[:n], np.full_like(p[n:], 1e3)]), n) if a.shape[1] == 2 else (p, n)
    monkeypatch.setattr(E, "pad_rows", wild)
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(1500, 3)).astype(np.float32)      # padded to 2048: 548 wild targets
    ys = (xs @ np.ones((3, 2), np.float32)).astype(np.float32)
    cfg = EnsembleConfig(num_members=2, d_in=3, d_out=2, hidden_mults=(8, 8), num_steps=300, chunk_steps=300,
                         batch_size=64, lr=3e-3)
    params, metrics = train_ensemble(cfg, jax.random.PRNGKey(0), xs, ys, progress=False)
    mean, _ = ensemble_apply(params, cfg, xs[:200])
    assert np.abs(np.asarray(mean) - ys[:200, None]).mean() < 0.25 * np.abs(ys).mean()   # mean (B, K, D)
