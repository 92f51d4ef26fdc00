"""Imagined ensemble-training pairs: indexing of starts and actions, and exact GRU targets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax import world_model as wm
from unisafe_jax.uncertainty.imagined import imagined_pairs


@pytest.fixture(scope="module")
def tiny():
    cfg = wm.world_model_preset("smoke", (("image", (32, 32, 3), "uint8"),), 2)
    params = wm.init_world_model(cfg, jax.random.PRNGKey(0))
    n, t = 3, 9
    feat = np.asarray(jax.random.normal(jax.random.PRNGKey(1), (n, t, wm.feat_dim(cfg))))
    # action[i, t] = (i, t) / 100: every pair's action tells where it came from
    ii, tt = np.meshgrid(np.arange(n), np.arange(t), indexing="ij")
    action = np.stack([ii, tt], -1).astype(np.float32) / 100.0
    length = np.array([9, 5, 3])
    return cfg, params, feat, action, length


def test_pairs_follow_the_dataset_actions_and_exact_targets(tiny):
    cfg, params, feat, action, length = tiny
    h = 3
    x, y = imagined_pairs(params, cfg, feat, action, length, h, max_starts=100, key=jax.random.PRNGKey(2))
    # starts need a_t .. a_{t+2} inside: t + 3 <= length - 1 -> traj 0: t = 0..5, traj 1: t = 0..1, traj 2: none
    n_starts = 6 + 2
    assert x.shape == (n_starts * (h - 1), feat.shape[-1] + 2) and y.shape == (n_starts * (h - 1), cfg.deter)
    acts = np.round(x[:, -2:] * 100).astype(int)
    starts = [(0, t) for t in range(6)] + [(1, t) for t in range(2)]
    want = np.array([(i, t + k + 1) for i, t in starts for k in range(h - 1)])
    np.testing.assert_array_equal(acts, want)
    # the target is the GRU's next deter from (stoch, deter) of the input and its action, whatever the sample
    s = wm.stoch_dim(cfg)
    f = jnp.asarray(x[:, :-2])
    state = wm.initial_state(cfg, (len(x),)).replace(stoch=f[:, :s], deter=f[:, s:])
    nxt = wm.img_step(params, cfg, state, jnp.asarray(x[:, -2:]), jax.random.PRNGKey(3), sample=True)
    np.testing.assert_allclose(np.asarray(nxt.deter), y, rtol=1e-4, atol=1e-5)
    # the first imagined latent of each start is the prior after a_t from the posterior feat
    f0 = jnp.asarray(np.stack([feat[i, t] for i, t in starts]))
    st0 = wm.initial_state(cfg, (len(starts),)).replace(stoch=f0[:, :s], deter=f0[:, s:])
    a0 = jnp.asarray(np.stack([action[i, t] for i, t in starts]))
    prior0 = wm.img_step(params, cfg, st0, a0, jax.random.PRNGKey(4), sample=True)
    np.testing.assert_allclose(x[::h - 1, s:-2], np.asarray(prior0.deter), rtol=1e-4, atol=1e-5)


def test_subsampling_and_errors(tiny):
    cfg, params, feat, action, length = tiny
    x, _ = imagined_pairs(params, cfg, feat, action, length, 3, max_starts=4, key=jax.random.PRNGKey(0))
    assert len(x) == 4 * 2
    with pytest.raises(ValueError, match="horizon"):
        imagined_pairs(params, cfg, feat, action, length, 1, 10, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="longer than"):
        imagined_pairs(params, cfg, feat, action, np.array([3, 3, 3]), 5, 10, jax.random.PRNGKey(0))
    # chunks smaller than the starts (last one padded) give the same pairs as one chunk
    full = imagined_pairs(params, cfg, feat, action, length, 3, 100, jax.random.PRNGKey(0), chunk=100, sample=False)
    parts = imagined_pairs(params, cfg, feat, action, length, 3, 100, jax.random.PRNGKey(0), chunk=3, sample=False)
    np.testing.assert_allclose(parts[0], full[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(parts[1], full[1], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="disagree"):
        imagined_pairs(params, cfg, feat, action[:, :-1], length, 3, 10, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="feat must be"):
        imagined_pairs(params, cfg, feat[..., :-1], action, length, 3, 10, jax.random.PRNGKey(0))
