"""RSSM and model functions: shapes, dtypes, resets, straight-through gradients, closed forms."""

import dataclasses

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import unisafe_jax.world_model as wm
from tests.world_model import jitted as J
from tests.world_model.synthetic import moving_dot
from unisafe_jax.world_model import rssm

B = 3


@pytest.fixture(scope="module")
def multi():
    """Two observation keys (image + vector), Gaussian latent."""
    traj = moving_dot(6, t=10, seed=3, vector=True)
    cfg = wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(traj), 2)
    return traj, cfg, wm.init_world_model(cfg, jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def disc():
    """Categorical latent 4 x 5 with a 3-head ensemble prior."""
    traj = moving_dot(4, t=8, seed=4)
    cfg = wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(traj), 2, stoch=4, discrete=5,
                                ensemble_heads=3)
    return traj, cfg, wm.init_world_model(cfg, jax.random.PRNGKey(0))


def _obs(traj, sl=slice(None)):
    return {k: jnp.asarray(v[sl]) for k, v in traj.obs.items()}


def _state_shapes(s, lead, cfg):
    S, D = wm.stoch_dim(cfg), cfg.deter
    assert s.deter.shape == lead + (D,) and s.stoch.shape == lead + (S,)
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(s))
    if cfg.discrete:
        assert s.logits.shape == lead + (S,) and s.mean.shape == lead + (0,)
    else:
        assert s.mean.shape == lead + (S,) and s.std.shape == lead + (S,) and s.logits.shape == lead + (0,)


@pytest.mark.parametrize("which", ["multi", "disc"])
def test_shapes_and_dtypes(which, request):
    traj, cfg, params = request.getfixturevalue(which)
    key = jax.random.PRNGKey(1)
    S, D, A, T = wm.stoch_dim(cfg), cfg.deter, cfg.action_dim, traj.max_len
    assert wm.feat_dim(cfg) == S + D
    s0 = wm.initial_state(cfg, (B,))
    _state_shapes(s0, (B,), cfg)
    assert wm.get_feat(s0).shape == (B, S + D)
    obs_t = {k: v[:B, 0] for k, v in _obs(traj).items()}
    post, prior = J.obs_step(params, cfg, s0, jnp.zeros((B, A)), obs_t, jnp.ones(B, bool), key, sample=False)
    _state_shapes(post, (B,), cfg)
    _state_shapes(prior, (B,), cfg)
    nxt = J.img_step(params, cfg, post, jnp.ones((B, A)), key, sample=False)
    _state_shapes(nxt, (B,), cfg)
    n = traj.num
    post, prior = J.observe(params, cfg, _obs(traj), jnp.asarray(traj.action), jnp.asarray(traj.is_first), key,
                            sample=False)
    _state_shapes(post, (n, T), cfg)
    _state_shapes(prior, (n, T), cfg)
    start = jax.tree_util.tree_map(lambda x: x[:, 2], post)
    states, acts = J.imagine(params, cfg, start, key, actions=jnp.zeros((n, 5, A)), sample=False)
    _state_shapes(states, (n, 5), cfg)
    assert acts.shape == (n, 5, A)
    feat = wm.get_feat(post)
    rec = J.decode(params, cfg, feat)
    for k, shape, _ in cfg.obs_spec:
        assert rec[k].shape == (n, T) + tuple(shape) and rec[k].dtype == jnp.float32
    m = J.failure_margin(params, cfg, feat)
    assert m.shape == (n, T) and m.dtype == jnp.float32
    assert bool(jnp.all(jnp.abs(m) <= 1.0))
    # closed form: margin = 2 sigmoid(logit) - 1
    np.testing.assert_allclose(m, 2 * jax.nn.sigmoid(J.failure_logit(params, cfg, feat)) - 1, atol=1e-6)
    enc = wm.encode_trajectories(params, cfg, traj, 4, key, sample=False)
    assert enc["feat"].shape == (n, T, S + D) and enc["deter"].shape == (n, T, D)
    assert enc["stoch"].shape == (n, T, S) and enc["margin"].shape == (n, T)


def test_encode_trajectories_matches_observe(multi):
    """Chunked, padded encoding (batch 4 over 6 trajectories) == one observe call (posterior mean)."""
    traj, cfg, params = multi
    enc = wm.encode_trajectories(params, cfg, traj, 4, jax.random.PRNGKey(0), sample=False)
    post, _ = J.observe(params, cfg, _obs(traj), jnp.asarray(traj.action), jnp.asarray(traj.is_first),
                         jax.random.PRNGKey(9), sample=False)
    np.testing.assert_allclose(enc["feat"], wm.get_feat(post), atol=1e-5)
    np.testing.assert_allclose(enc["margin"], J.failure_margin(params, cfg, wm.get_feat(post)), atol=1e-5)


def test_episode_reset_restarts_from_zero_state(multi):
    """An is_first inside a sequence makes the posterior identical to a fresh sequence from there."""
    traj, cfg, params = multi
    key = jax.random.PRNGKey(0)
    n = traj.num
    perm = np.roll(np.arange(n), 1)  # trajectory i continues with the start of trajectory i-1
    obs = {k: jnp.concatenate([v[:, :5], v[perm, :5]], 1) for k, v in _obs(traj).items()}
    action = jnp.concatenate([traj.action[:, :5], traj.action[perm, :5]], 1)
    first = jnp.zeros((n, 10), bool).at[:, 0].set(True).at[:, 5].set(True)
    joined, _ = J.observe(params, cfg, obs, action, first, key, sample=False)
    fresh, _ = J.observe(params, cfg, _obs(traj), jnp.asarray(traj.action), jnp.asarray(traj.is_first), key,
                         sample=False)
    fresh = jax.tree_util.tree_map(lambda x: x[perm, :5], fresh)
    np.testing.assert_allclose(joined.deter[:, 5:], fresh.deter, atol=1e-5)
    np.testing.assert_allclose(joined.stoch[:, 5:], fresh.stoch, atol=1e-5)
    # without the reset flag the same inputs give a different state (so the check can fail)
    carried, _ = J.observe(params, cfg, obs, action, first.at[:, 5].set(False), key, sample=False)
    assert not np.allclose(carried.deter[:, 5], fresh.deter[:, 0], atol=1e-3)
    # obs_step with is_first ignores an arbitrary previous state and action
    rand = jax.tree_util.tree_map(lambda x: jax.random.normal(key, x.shape), wm.initial_state(cfg, (B,)))
    obs_t = {k: v[:B, 3] for k, v in _obs(traj).items()}
    a = jnp.ones((B, 2))
    p1, _ = J.obs_step(params, cfg, rand, a, obs_t, jnp.ones(B, bool), key, sample=False)
    p0, _ = J.obs_step(params, cfg, wm.initial_state(cfg, (B,)), 0 * a, obs_t, jnp.ones(B, bool), key, sample=False)
    np.testing.assert_allclose(p1.deter, p0.deter, atol=1e-6)
    p2, _ = J.obs_step(params, cfg, rand, a, obs_t, jnp.zeros(B, bool), key, sample=False)
    assert not np.allclose(p2.deter, p0.deter, atol=1e-3)


def test_imagine_matches_manual_steps_and_policy(multi):
    traj, cfg, params = multi
    key = jax.random.PRNGKey(0)
    start = J.img_step(params, cfg, wm.initial_state(cfg, (B,)), jnp.ones((B, 2)), key, sample=False)
    acts = jax.random.uniform(key, (B, 4, 2), minval=-1, maxval=1)
    states, out_acts = J.imagine(params, cfg, start, key, actions=acts, sample=False)
    s = start
    for h in range(4):
        s = J.img_step(params, cfg, s, acts[:, h], key, sample=False)
        np.testing.assert_allclose(states.deter[:, h], s.deter, atol=1e-5)
    np.testing.assert_array_equal(out_acts, acts)
    policy = lambda feat, k: jnp.tanh(feat[..., :2] * 3.0)
    states, pacts = J.imagine(params, cfg, start, key, policy=policy, horizon=3, sample=False)
    np.testing.assert_allclose(pacts[:, 0], policy(wm.get_feat(start), None), atol=1e-6)
    np.testing.assert_allclose(pacts[:, 2], policy(wm.get_feat(jax.tree_util.tree_map(lambda x: x[:, 1], states)),
                                                   None), atol=1e-6)
    with pytest.raises(ValueError, match="exactly one"):
        J.imagine(params, cfg, start, key)


def test_straight_through_categorical_gradients(disc):
    traj, cfg, params = disc
    key = jax.random.PRNGKey(2)
    obs = _obs(traj)
    w = jax.random.normal(key, (wm.stoch_dim(cfg),))

    def f(p):
        post, _ = J.observe(p, cfg, obs, jnp.asarray(traj.action), jnp.asarray(traj.is_first), key)
        return jnp.sum(post.stoch * w), post

    (val, post), g = jax.value_and_grad(f, has_aux=True)(params)
    onehot = np.asarray(post.stoch).reshape(post.stoch.shape[:-1] + (cfg.stoch, cfg.discrete))
    np.testing.assert_allclose(onehot.sum(-1), 1.0, atol=1e-5)  # forward value: exact one-hot samples
    assert set(np.round(onehot, 5).ravel()) <= {0.0, 1.0}
    for name in ("obs_out", "encoder", "gru"):
        gn = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(g[name]))))
        assert np.isfinite(gn) and gn > 1e-6, name


def test_prior_ensemble_members(disc, multi):
    traj, cfg, params = disc
    key = jax.random.PRNGKey(0)
    s = J.img_step(params, cfg, wm.initial_state(cfg, (B,)), jnp.ones((B, 2)), key, sample=False)
    mean, std = J.prior_ensemble(params, cfg, s, -jnp.ones((B, 2)))
    assert mean.shape == (3, B, wm.stoch_dim(cfg)) and std.shape == mean.shape
    for k in range(3):
        pk = J.img_step(params, cfg, s, -jnp.ones((B, 2)), key, sample=False, member=jnp.int32(k))
        np.testing.assert_allclose(mean[k], jnp.exp(pk.logits), atol=1e-6)
    np.testing.assert_allclose(std, jnp.sqrt(mean * (1 - mean)), atol=1e-6)
    assert float(jnp.max(jnp.abs(mean[0] - mean[1]))) > 1e-4  # heads differ
    _, mcfg, mparams = multi
    with pytest.raises(ValueError, match="ensemble_heads"):
        J.prior_ensemble(mparams, mcfg, wm.initial_state(mcfg, (B,)), jnp.ones((B, 2)))


@settings(max_examples=5, deadline=None)
@given(st.integers(0, 10_000))
def test_kl_matches_distrax(seed):
    """Closed-form KLs against distrax (an independent implementation)."""
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    shape = {"obs_spec": (("x", (3,), "float32"),), "action_dim": 1}
    g = wm.WorldModelConfig(stoch=6, **shape)
    m1, m2 = jax.random.normal(k[0], (2, 6)), jax.random.normal(k[1], (2, 6))
    s1, s2 = jnp.exp(jax.random.normal(k[2], (2, 6))), jnp.exp(jax.random.normal(k[3], (2, 6)))
    e = jnp.zeros((2, 0))
    q = rssm.RSSMState(deter=e, stoch=m1, mean=m1, std=s1, logits=e)
    p = rssm.RSSMState(deter=e, stoch=m2, mean=m2, std=s2, logits=e)
    ref = distrax.MultivariateNormalDiag(m1, s1).kl_divergence(distrax.MultivariateNormalDiag(m2, s2))
    np.testing.assert_allclose(wm.kl_divergence(g, q, p), ref, rtol=1e-4, atol=1e-5)
    c = wm.WorldModelConfig(stoch=3, discrete=4, **shape)
    lq = jax.nn.log_softmax(3 * jax.random.normal(k[0], (2, 3, 4)))
    lp = jax.nn.log_softmax(3 * jax.random.normal(k[1], (2, 3, 4)))
    q = rssm.RSSMState(deter=e, stoch=e, mean=e, std=e, logits=lq.reshape(2, 12))
    p = rssm.RSSMState(deter=e, stoch=e, mean=e, std=e, logits=lp.reshape(2, 12))
    ref = distrax.Categorical(logits=lq).kl_divergence(distrax.Categorical(logits=lp)).sum(-1)
    np.testing.assert_allclose(wm.kl_divergence(c, q, p), ref, rtol=1e-4, atol=1e-5)


def test_failure_class_weights():
    cfg = wm.WorldModelConfig(obs_spec=(("x", (3,), "float32"),), action_dim=1, failure_max_weight=4.0)
    label = np.array([[1] * 9 + [-1], [1] * 10], np.int8)
    # 1 failure in 20 valid steps: w_fail = 0.5 / 0.05 = 10 -> capped at 4; w_safe = 0.5 / 0.95
    np.testing.assert_allclose(wm.failure_class_weights(cfg, label), [4.0, 0.5 / 0.95], rtol=1e-6)
    none = wm.WorldModelConfig(obs_spec=cfg.obs_spec, action_dim=1, failure_weighting="none")
    np.testing.assert_array_equal(wm.failure_class_weights(none, label), [1.0, 1.0])


def test_config_errors():
    spec = (("image", (16, 16, 3), "uint8"),)
    with pytest.raises(ValueError, match="failure_weighting"):
        wm.WorldModelConfig(obs_spec=spec, action_dim=2, failure_weighting="focal")
    with pytest.raises(ValueError, match="square"):
        wm.WorldModelConfig(obs_spec=(("image", (24, 24, 3), "uint8"),), action_dim=2)
    with pytest.raises(ValueError, match="unknown world-model preset"):
        wm.world_model_preset("huge", spec, 2)
    with pytest.raises(ValueError, match="dtype"):
        wm.WorldModelConfig(obs_spec=(("v", (3,), "float64"),), action_dim=2)


def test_bfloat16_compute_keeps_loss_and_gradients(multi):
    """bf16 convs / dense layers in encoder, decoder and RSSM (GRU included): loss within 0.1 %, every parameter group's
    gradient within 5 % (relative L2) of the float32 computation on the same params and batch."""
    traj, cfg, params = multi
    cfg16 = dataclasses.replace(cfg, compute_dtype="bfloat16")
    batch = {"obs": _obs(traj), "action": jnp.asarray(traj.action), "is_first": jnp.asarray(traj.is_first),
             "label": jnp.asarray(traj.label, jnp.int32), "mask": jnp.asarray(traj.valid_mask(), jnp.float32)}
    f = jax.jit(jax.value_and_grad(lambda p, c: wm.world_model_loss(p, c, batch, jax.random.PRNGKey(1),
                                                                    jnp.ones(2))[0]), static_argnums=1)
    (l32, g32), (l16, g16) = f(params, cfg), f(params, cfg16)
    assert abs(float(l16) - float(l32)) < 1e-3 * abs(float(l32))
    flat = lambda g: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)])
    for name in g32:
        a, b = flat(g32[name]), flat(g16[name])
        assert b.dtype == np.float32 and np.linalg.norm(a - b) < 0.05 * np.linalg.norm(a), name


def test_scan_unroll_gives_the_same_posterior(multi):
    """Unrolling the observe scan (including a length that does not divide T) is the same function."""
    traj, cfg, params = multi
    key = jax.random.PRNGKey(2)
    args = (_obs(traj), jnp.asarray(traj.action), jnp.asarray(traj.is_first), key)
    ref, ref_prior = J.observe(params, cfg, *args, sample=True)
    for u in (3, 64):
        post, prior = J.observe(params, dataclasses.replace(cfg, scan_unroll=u), *args, sample=True)
        np.testing.assert_allclose(post.deter, ref.deter, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(post.stoch, ref.stoch, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(prior.mean, ref_prior.mean, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="scan_unroll"):
        dataclasses.replace(cfg, scan_unroll=0)


def test_imagination_uses_the_training_action_alignment():
    """Action a_t is taken after observation o_t (dataset convention). The observe scan's prior at
    t + 1 is img_step(posterior_t, a_t); open-loop imagination from posterior_t with the trajectory's
    own actions a_t, a_{t+1}, ... must produce exactly that prior at t + 1 (same deter, same stats):
    a shift by one step would be an off-by-one between training and imagination."""
    import unisafe_jax.world_model as wm
    from tests.world_model.synthetic import moving_dot

    traj = moving_dot(4, t=12, seed=2)
    cfg = wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(traj), 2, cnn_depth=4)
    params = wm.init_world_model(cfg, jax.random.PRNGKey(0))
    obs = {"image": jnp.asarray(traj.obs["image"])}
    act = jnp.asarray(traj.action)
    post, prior = wm.observe(params, cfg, obs, act, jnp.asarray(traj.is_first), jax.random.PRNGKey(1), sample=False)
    for t in (2, 5):
        start = jax.tree_util.tree_map(lambda x: x[:, t], post)
        states, used = wm.imagine(params, cfg, start, jax.random.PRNGKey(2), actions=act[:, t:t + 3], sample=False)
        np.testing.assert_allclose(np.asarray(used), np.asarray(act[:, t:t + 3]))
        np.testing.assert_allclose(np.asarray(states.deter[:, 0]), np.asarray(prior.deter[:, t + 1]), atol=1e-5)
        np.testing.assert_allclose(np.asarray(states.mean[:, 0]), np.asarray(prior.mean[:, t + 1]), atol=1e-5)
        # the shifted alignment (imagining with a_{t+1} first) does not match
        shifted, _ = wm.imagine(params, cfg, start, jax.random.PRNGKey(2), actions=act[:, t + 1:t + 4], sample=False)
        differs = np.abs(np.asarray(shifted.deter[:, 0]) - np.asarray(prior.deter[:, t + 1])).max(-1) > 1e-4
        moved = np.abs(np.asarray(act[:, t]) - np.asarray(act[:, t + 1])).max(-1) > 0
        assert np.all(differs[moved])


def test_overshooting_kl_matches_an_explicit_loop_over_starts_and_distances():
    """Independent reference for the index bookkeeping: for every start (b, t) and distance j = 2..K,
    imagine j steps from post[b, t] with action[b, t .. t+j-1] one trajectory at a time, and compare
    with post[b, t + j] where both steps are valid (prior means, so the result is deterministic)."""
    from unisafe_jax.world_model import init_world_model, world_model_preset
    from unisafe_jax.world_model import rssm as R
    from unisafe_jax.world_model.model import overshooting_kl

    cfg = world_model_preset("smoke", (("v", (3,), "float32"),), 2, overshoot=3, kl_free=0.0)
    params = init_world_model(cfg, jax.random.PRNGKey(0))
    b, t = 2, 6
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    embed = jax.random.normal(k[0], (b, t, 5))
    params = dict(params)
    params["obs_out"] = jax.tree_util.tree_map(lambda x: x, params["obs_out"])
    action = jax.random.normal(k[1], (b, t, 2))
    mask = jnp.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 0, 0]], jnp.float32)
    # a posterior sequence: any RSSMState sequence with positive std will do
    mean = jax.random.normal(k[2], (b, t, cfg.stoch))
    std = 0.2 + jax.nn.softplus(jax.random.normal(k[3], (b, t, cfg.stoch)))
    deter = jnp.tanh(jax.random.normal(k[2], (b, t, cfg.deter)))
    z = jnp.zeros((b, t, 0))
    post = R.RSSMState(deter=deter, stoch=mean, mean=mean, std=std, logits=z)
    got = overshooting_kl(params, cfg, post, action, mask, jax.random.PRNGKey(2), sample=False)
    total, count = 0.0, 0
    for i in range(b):
        for s in range(t):
            state = jax.tree_util.tree_map(lambda x: x[i:i + 1, s], post)
            for j in range(1, 4):
                if s + j >= t:
                    break
                state = R.img_step(params, cfg, state, action[i:i + 1, s + j - 1], jax.random.PRNGKey(0), False)
                if j >= 2 and mask[i, s] and mask[i, s + j]:
                    tgt = jax.tree_util.tree_map(lambda x: x[i:i + 1, s + j], post)
                    total += float(R.kl_divergence(cfg, tgt, state)[0])
                    count += 1
    assert count > 0
    np.testing.assert_allclose(float(got), total / count, rtol=1e-5)


def test_open_loop_loss_scores_each_imagined_frame_against_the_next_true_frame(monkeypatch):
    """Index bookkeeping against an oracle: the 'prior' returns as its state the action it was given,
    and action[:, t] is set to obs[:, t + 1], so imagined frame h (after action c + h) equals the true
    obs[:, c + 1 + h] -- the loss is then exactly 0, while any shift by one frame makes it positive."""
    from unisafe_jax.world_model import model as M
    from unisafe_jax.world_model import rssm as R
    from unisafe_jax.world_model import world_model_preset

    cfg = world_model_preset("smoke", (("v", (3,), "float32"),), 3, open_loop=2)
    b, t = 2, 7
    obs = jax.random.normal(jax.random.PRNGKey(0), (b, t, 3))
    mask = jnp.array([[1.0] * t, [1.0] * 5 + [0.0] * 2])
    z = jnp.zeros((b, t, 0))
    post = R.RSSMState(deter=jnp.zeros((b, t, cfg.deter)), stoch=jnp.zeros((b, t, 3)), mean=z, std=z, logits=z)

    def oracle(params, config, start, key, actions=None, sample=True, member=None, shift=0):
        a = jnp.roll(actions, shift, 1)
        zz = jnp.zeros(a.shape[:-1] + (0,))
        return R.RSSMState(deter=jnp.zeros(a.shape[:-1] + (cfg.deter,)), stoch=a, mean=zz, std=zz, logits=zz), a

    monkeypatch.setattr(M, "decode", lambda params, config, feat: {"v": feat[..., :3]})
    action = jnp.concatenate([obs[:, 1:], obs[:, -1:]], 1)          # action[:, t] = obs[:, t + 1]
    batch = {"obs": {"v": obs}, "action": action, "mask": mask}
    monkeypatch.setattr(M.rssm, "imagine", oracle)
    assert float(M.open_loop_loss(None, cfg, post, batch, jax.random.PRNGKey(0))) == pytest.approx(0.0, abs=1e-6)
    monkeypatch.setattr(M.rssm, "imagine", lambda *a, **k: oracle(*a, **k, shift=1))
    assert float(M.open_loop_loss(None, cfg, post, batch, jax.random.PRNGKey(0))) > 0.1
    with pytest.raises(ValueError, match="windows"):
        M.open_loop_loss(None, dataclasses.replace(cfg, open_loop=6), post, batch, jax.random.PRNGKey(0))
