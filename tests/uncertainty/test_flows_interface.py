"""Spline flow density against a known Gaussian; the uncertainty interface for every method."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.uncertainty import (METHODS, EnsembleConfig, FlowConfig, ensemble_apply, flow_log_prob,
                                     init_ensemble, init_flow, jrd, log_jrd, make_uncertainty_fn,
                                     make_uncertainty_fn_all_actions, max_aleatoric, total_variance, train_flow)

L = np.array([[1.0, 0.0], [0.8, 0.5]])
SHIFT = np.array([2.0, -1.0])


def _gauss(rng, n):
    return (rng.normal(size=(n, 2)) @ L.T + SHIFT).astype(np.float32)


@pytest.fixture(scope="module")
def flow():
    cfg = FlowConfig(dim=2, num_layers=4, hidden=32, num_bins=8, lr=2e-3, batch_size=256,
                     num_steps=1000, chunk_steps=500, train_noise=0.0)
    params, _ = train_flow(cfg, jax.random.PRNGKey(0), _gauss(np.random.default_rng(0), 5000), progress=False)
    return params, cfg


def test_flow_matches_known_density(flow):
    params, cfg = flow
    x = _gauss(np.random.default_rng(1), 5000)
    cov = L @ L.T
    entropy = 0.5 * np.log(np.linalg.det(2 * np.pi * np.e * cov))
    nll = -float(jnp.mean(flow_log_prob(params, cfg, x)))
    # the untrained (identity) flow ignores the correlation and is ~0.64 nats worse
    assert abs(nll - entropy) < 0.06, (nll, entropy)
    g = np.linspace(-5, 9, 200)
    gx, gy = np.meshgrid(g, g - 3.0)
    pts = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float32)
    integral = float(jnp.sum(jnp.exp(flow_log_prob(params, cfg, pts)))) * (g[1] - g[0]) ** 2
    assert integral == pytest.approx(1.0, abs=0.02)


def test_flow_identity_at_init_is_standardised_gaussian():
    cfg = FlowConfig(dim=3, num_layers=2, hidden=8)
    mean, std = np.array([1.0, -2.0, 0.5]), np.array([2.0, 0.5, 1.0])
    p = init_flow(cfg, jax.random.PRNGKey(0), mean, std)
    x = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    ref = -0.5 * np.sum(np.log(2 * np.pi * std ** 2) + ((x - mean) / std) ** 2, -1)
    np.testing.assert_allclose(flow_log_prob(p, cfg, x), ref, rtol=1e-4, atol=1e-4)


def test_flow_bad_inputs():
    cfg = FlowConfig(dim=2, num_steps=1)
    with pytest.raises(ValueError, match="NaN"):
        train_flow(cfg, jax.random.PRNGKey(0), np.array([[0.0, np.nan], [1.0, 2.0], [3, 4]]), progress=False)
    with pytest.raises(ValueError, match=r"data must have shape \(M, dim=2\)"):
        train_flow(cfg, jax.random.PRNGKey(0), np.zeros((5, 3)), progress=False)
    with pytest.raises(ValueError, match="dim >= 2"):
        FlowConfig(dim=1)


ECFG = EnsembleConfig(num_members=3, d_in=6, d_out=4, hidden_mults=(2, 2, 2, 2))


def _np_log_pairwise_cs(mean, var):
    """numpy reference: B_ij = -log int p_i p_j + 1/2 log int p_i^2 + 1/2 log int p_j^2 (Gaussian integrals)."""
    k = mean.shape[-2]
    out = []
    for m, v in zip(mean, var):
        b = []
        for i in range(k):
            for j in range(i + 1, k):
                phi = v[i] + v[j]
                log_pq = -0.5 * np.sum(np.log(2 * np.pi * phi) + (m[i] - m[j]) ** 2 / phi)
                log_pp = -0.5 * np.sum(np.log(4 * np.pi * v[i]))
                log_qq = -0.5 * np.sum(np.log(4 * np.pi * v[j]))
                b.append(-log_pq + 0.5 * (log_pp + log_qq))
        b = np.asarray(b)
        out.append(np.log(max(-np.log(np.mean(np.exp(-b))), 1e-6)))
    return np.asarray(out)


def test_interface_ensemble_methods_and_all_actions():
    p = init_ensemble(ECFG, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    z = rng.normal(size=(5, 3)).astype(np.float32)
    acts = np.eye(3, dtype=np.float32)
    x = np.concatenate([z[:, None].repeat(3, 1), acts[None].repeat(5, 0)], -1).reshape(15, 6)
    mean, var = ensemble_apply(p, ECFG, x)
    refs = {"jrd": log_jrd(mean, var), "jrd_abs": np.log(np.maximum(np.abs(jrd(mean, var)), 1e-6)), "total": np.var(np.asarray(mean), axis=1).mean(-1),
            "max_aleatoric": np.max(np.linalg.norm(np.asarray(var), axis=-1), axis=1),
            "pairwise_cs": _np_log_pairwise_cs(np.asarray(mean, np.float64), np.asarray(var, np.float64))}
    for method, ref in refs.items():
        u_all = make_uncertainty_fn_all_actions(method, p, ECFG)(z, acts)
        assert u_all.shape == (5, 3)
        np.testing.assert_allclose(np.asarray(u_all).ravel(), ref, rtol=2e-4, atol=1e-6)
        if method == "jrd":
            u = make_uncertainty_fn(method, p, ECFG)(z, np.repeat(acts[1:2], 5, 0))
            np.testing.assert_allclose(u, np.asarray(u_all)[:, 1], rtol=2e-4, atol=1e-6)
    np.testing.assert_allclose(total_variance(mean), refs["total"], rtol=1e-5)
    np.testing.assert_allclose(max_aleatoric(var), refs["max_aleatoric"], rtol=1e-5)


def test_interface_density_methods():
    fz = FlowConfig(dim=3, num_layers=2, hidden=8)
    fza = dataclasses.replace(fz, dim=6)
    pz, pza = init_flow(fz, jax.random.PRNGKey(0)), init_flow(fza, jax.random.PRNGKey(1))
    z = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    a = np.eye(3, dtype=np.float32)[[0, 1, 2, 0]]
    np.testing.assert_allclose(make_uncertainty_fn("density_z", pz, fz)(z, a), -flow_log_prob(pz, fz, z), rtol=1e-5)
    za = np.concatenate([z, a], -1)
    np.testing.assert_allclose(make_uncertainty_fn("density_za", pza, fza)(z, a), -flow_log_prob(pza, fza, za),
                               rtol=1e-5)


def test_interface_errors():
    p = init_ensemble(ECFG, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="unknown uncertainty method 'bogus'.*jrd"):
        make_uncertainty_fn("bogus", p, ECFG)
    with pytest.raises(TypeError, match="EnsembleConfig"):
        make_uncertainty_fn("jrd", p, FlowConfig(dim=2))
    with pytest.raises(ValueError, match="same B"):
        make_uncertainty_fn("jrd", p, ECFG)(np.zeros((4, 3)), np.zeros((5, 3)))
    assert set(METHODS) == {"jrd", "jrd_abs", "pairwise_cs", "total", "max_aleatoric", "density_z", "density_za", "ensemble_rssm"}


def test_interface_ensemble_rssm():
    wm = pytest.importorskip("unisafe_jax.world_model")
    spec = (("vec", (4,), "float32"),)
    cfg = wm.world_model_preset("smoke", spec, 3, ensemble_heads=3)
    params = jax.jit(wm.init_world_model, static_argnums=0)(cfg, jax.random.PRNGKey(0))
    s = wm.stoch_dim(cfg)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(6, s + cfg.deter)).astype(np.float32)
    a = np.eye(3, dtype=np.float32)[rng.integers(0, 3, 6)]
    u = make_uncertainty_fn("ensemble_rssm", params, cfg)(z, a)
    state = wm.initial_state(cfg, (6,)).replace(stoch=jnp.asarray(z[:, :s]), deter=jnp.asarray(z[:, s:]))
    mean, _ = jax.jit(wm.prior_ensemble, static_argnums=1)(params, cfg, state, jnp.asarray(a))
    np.testing.assert_allclose(u, np.var(np.asarray(mean), axis=0).mean(-1), rtol=1e-4)
    assert np.all(np.asarray(u) > 0)
    u_all = make_uncertainty_fn_all_actions("ensemble_rssm", params, cfg)(z, np.eye(3, dtype=np.float32))
    assert u_all.shape == (6, 3)
    with pytest.raises(ValueError, match="ensemble_heads > 0"):
        make_uncertainty_fn("ensemble_rssm", params, wm.world_model_preset("smoke", spec, 3))
