"""The PyTorch benchmark computes the same ensemble + log JRD as the JAX code (skipped without torch)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import jax.numpy as jnp

from benchmarks import bench_ensemble_jrd_torch as tb
from unisafe_jax.uncertainty import EnsembleConfig, EnsembleParams, log_jrd_from_logvar
from unisafe_jax.uncertainty.ensemble import ensemble_apply_logvar, identity_norm


def test_torch_matches_jax():
    k, d_in, d_out = 3, 6, 4
    layers, _ = tb.make_params(k, d_in, d_out, torch.device("cpu"), seed=0)
    gen = torch.Generator().manual_seed(1)
    layers = [(w, torch.randn(b.shape, generator=gen) * 0.1, (1 + 0.1 * torch.randn(g.shape, generator=gen),
               0.1 * torch.randn(be.shape, generator=gen))) for w, b, (g, be) in layers]
    members = {}
    for i, (w, b, (g, be)) in enumerate(layers):
        members[f"Dense_{i}"] = {"kernel": jnp.asarray(w.numpy()), "bias": jnp.asarray(b[:, 0].numpy())}
        if i < len(layers) - 1:
            members[f"LayerNorm_{i}"] = {"scale": jnp.asarray(g[:, 0].numpy()), "bias": jnp.asarray(be[:, 0].numpy())}
    cfg = EnsembleConfig(num_members=k, d_in=d_in, d_out=d_out)
    params = EnsembleParams(members=members, norm=identity_norm(cfg))
    x = np.random.default_rng(0).normal(size=(9, d_in)).astype(np.float32)
    torch.backends.cuda.matmul.allow_tf32 = False
    mean_t, logvar_t = tb.ensemble_forward(layers, torch.from_numpy(x))
    mean_j, logvar_j = ensemble_apply_logvar(params, cfg, x)
    np.testing.assert_allclose(mean_t.transpose(0, 1).numpy(), mean_j, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(logvar_t.transpose(0, 1).numpy(), logvar_j, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(tb.log_jrd(mean_t, logvar_t).numpy(), log_jrd_from_logvar(mean_j, logvar_j),
                               rtol=1e-4, atol=1e-4)
    # and the JRD alone on spread-out random members (both code paths of the closed form)
    rng = np.random.default_rng(2)
    for scale in (1e-3, 1.0):
        m = rng.normal(size=(5, 8, 16)).astype(np.float32) * scale
        s = rng.normal(size=(5, 8, 16)).astype(np.float32) * 0.01
        ref = log_jrd_from_logvar(np.swapaxes(m, 0, 1), np.swapaxes(s, 0, 1))
        np.testing.assert_allclose(tb.log_jrd(torch.from_numpy(m), torch.from_numpy(s)).numpy(), ref,
                                   rtol=1e-4, atol=1e-4)
