"""Latent imagination env on a tiny random world model: margins, horizon, auto-reset, privileged mask,
and the world-model-wired filter end to end."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.reachability.bellman import augmented_margin
from unisafe_jax.reachability.imagination import MarginSpec, StartPool, latent_env
from unisafe_jax.world_model import failure_margin, get_feat, img_step, init_world_model, world_model_preset

EPS, KAPPA = 0.3, 2.0


@pytest.fixture(scope="module")
def wm():
    cfg = world_model_preset("smoke", (("vec", (4,), "float32"),), action_dim=3)
    return cfg, init_world_model(cfg, jax.random.PRNGKey(0))


def u_apply(p, z, a):  # toy uncertainty: grows with |z| and with action 2
    return p["w"] * jnp.mean(z ** 2, -1) + a[:, 2]


def _pool(cfg, n=16, priv=None):
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    return StartPool(stoch=jax.random.normal(k1, (n, 8)), deter=jax.random.normal(k2, (n, cfg.deter)), priv=priv)


def test_latent_step_margin_matches_definition(wm):
    cfg, params = wm
    acts = jnp.eye(3)
    env = latent_env(params, cfg, u_apply, {"w": jnp.float32(0.5)}, _pool(cfg), EPS, KAPPA, horizon=3,
                     discrete_actions=acts, sample=False, margin=MarginSpec(ood_form="linear"))
    s = env.reset(jax.random.PRNGKey(2), 8)
    a = jnp.array([0, 1, 2, 0, 1, 2, 0, 1], jnp.int32)
    s1, tr = env.step(s, a, jax.random.PRNGKey(3))
    # independent recomputation
    from unisafe_jax.world_model import initial_state
    z = initial_state(cfg, (8,)).replace(stoch=s.inner["stoch"], deter=s.inner["deter"])
    prior = img_step(params, cfg, z, acts[a], jax.random.PRNGKey(9), sample=False)
    l_z = failure_margin(params, cfg, get_feat(prior))
    u = 0.5 * jnp.mean(get_feat(z) ** 2, -1) + acts[a][:, 2]
    np.testing.assert_allclose(np.asarray(tr.margin), np.asarray(jnp.minimum(l_z, KAPPA * (EPS - u))), atol=1e-5)
    np.testing.assert_allclose(np.asarray(tr.next_obs), np.asarray(get_feat(prior)), atol=1e-5)
    assert tr.obs.shape == (8, 8 + cfg.deter) and not bool(tr.done.any())
    # fixed horizon 3: done on the third step, then auto-reset (t back to 0, obs from the pool); by
    # default (issue 30) the horizon ENDS the episode: the last step is terminal (target = margin alone)
    s2, tr2 = env.step(s1, a, jax.random.PRNGKey(4))
    s3, tr3 = env.step(s2, a, jax.random.PRNGKey(5))
    assert not bool(tr2.terminal.any()) and not bool(tr2.done.any())
    assert bool(tr3.done.all()) and bool(tr3.terminal.all()) and int(s3.t.max()) == 0
    # the old time limit: done but not terminal (the target bootstraps)
    env_b = latent_env(params, cfg, u_apply, {"w": jnp.float32(0.5)}, _pool(cfg), EPS, KAPPA, horizon=3,
                       discrete_actions=acts, sample=False, margin=MarginSpec(ood_form="linear"), time_limit="bootstrap")
    sb = env_b.reset(jax.random.PRNGKey(2), 8)
    for k in (3, 4):
        sb, _ = env_b.step(sb, a, jax.random.PRNGKey(k))
    _, trb = env_b.step(sb, a, jax.random.PRNGKey(5))
    assert bool(trb.done.all()) and not bool(trb.terminal.any())
    pool_feats = np.concatenate([np.asarray(_pool(cfg).stoch), np.asarray(_pool(cfg).deter)], -1)
    d = np.abs(np.asarray(s3.obs)[:, None, :] - pool_feats[None]).max(-1).min(-1)
    assert np.all(d < 1e-6)


def test_start_epsilon_judges_only_each_rollouts_first_transition(wm):
    """start_epsilon: the transition scored at a pool start (t = 0, also after an auto-reset) meets
    start_epsilon, every imagined one epsilon -- recomputed by hand from the same latents."""
    cfg, params = wm
    acts = jnp.eye(3)
    start_eps = EPS + 1.5
    kw = dict(horizon=3, discrete_actions=acts, sample=False, margin=MarginSpec(use_lz=False, ood_form="linear"))
    env = latent_env(params, cfg, u_apply, {"w": jnp.float32(0.5)}, _pool(cfg), EPS, KAPPA, start_epsilon=start_eps, **kw)
    plain = latent_env(params, cfg, u_apply, {"w": jnp.float32(0.5)}, _pool(cfg), EPS, KAPPA, **kw)
    a = jnp.array([0, 1, 2, 0, 1, 2, 0, 1], jnp.int32)
    s, sp = env.reset(jax.random.PRNGKey(2), 8), plain.reset(jax.random.PRNGKey(2), 8)
    for t in range(5):     # steps 0, 1, 2 | auto-reset | 0, 1
        u = 0.5 * jnp.mean(s.obs ** 2, -1) + acts[a][:, 2]
        eps = start_eps if t in (0, 3) else EPS
        s_next, tr = env.step(s, a, jax.random.PRNGKey(10 + t))
        sp, trp = plain.step(sp, a, jax.random.PRNGKey(10 + t))
        np.testing.assert_allclose(np.asarray(tr.margin), np.asarray(jnp.minimum(1.0, KAPPA * (eps - u))), atol=1e-5)
        np.testing.assert_allclose(np.asarray(trp.margin), np.asarray(jnp.minimum(1.0, KAPPA * (EPS - u))), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(tr.next_obs), np.asarray(trp.next_obs))   # same latents
        s = s_next
    with pytest.raises(ValueError, match="start_epsilon"):
        latent_env(params, cfg, u_apply, {"w": jnp.float32(0.5)}, _pool(cfg), EPS, KAPPA, start_epsilon=float("nan"), **kw)


def test_start_epsilon_follows_each_rows_own_resets(wm):
    """Rows whose rollouts end at different steps (a privileged exit, x += 0.4 per step out of x <= 1):
    each row's transition right after its own reset meets start_epsilon, the others epsilon. The
    expected threshold is tracked by hand from each row's done flags, not from the env's state."""
    cfg, params = wm
    acts = jnp.eye(3)
    start_eps = EPS + 1.5
    priv = jnp.stack([jnp.linspace(-0.6, 0.9, 16), jnp.zeros(16)], -1)
    env = latent_env(params, cfg, u_apply, {"w": jnp.float32(0.5)}, _pool(cfg, priv=priv), EPS, KAPPA,
                     start_epsilon=start_eps, horizon=6, discrete_actions=acts, sample=False,
                     margin=MarginSpec(use_lz=False, ood_form="linear"),
                     priv_step=lambda p, a: p.at[:, 0].add(0.4), priv_terminal=lambda p: p[:, 0] > 1.0)
    n = 32
    s = env.reset(jax.random.PRNGKey(2), n)
    a = jnp.array([0, 1, 2, 0] * (n // 4), jnp.int32)
    at_start = np.ones(n, bool)                      # every row starts at a pool latent
    staggered = set()
    for t in range(8):
        u = 0.5 * jnp.mean(s.obs ** 2, -1) + acts[a][:, 2]
        eps = np.where(at_start, start_eps, EPS)
        exits = np.asarray(s.inner["priv"][:, 0]) + 0.4 > 1.0    # the exit itself is terminal with margin +1
        s, tr = env.step(s, a, jax.random.PRNGKey(20 + t))
        want = np.where(exits, 1.0, np.minimum(1.0, KAPPA * (eps - np.asarray(u))))
        np.testing.assert_allclose(np.asarray(tr.margin), want, atol=1e-5, err_msg=f"step {t}")
        done = np.asarray(tr.done)
        if done.any() and not done.all():
            staggered.add(t)
        at_start = done                              # the next transition of a finished row is at its new start
    assert len(staggered) >= 2                       # rows really did reset at different steps


def test_variants_and_privileged_mask(wm):
    cfg, params = wm
    acts = jnp.eye(3)
    priv = jnp.concatenate([jnp.linspace(-1, 1, 16)[:, None], jnp.zeros((16, 1))], -1)
    pool = _pool(cfg, priv=priv)
    common = dict(discrete_actions=acts, sample=False, priv_step=lambda p, a: p,
                  priv_mask=lambda p: p[:, 0] < 0.0)   # OOD term only where x < 0
    u_params = {"w": jnp.float32(100.0)}           # everything very uncertain
    uni = latent_env(params, cfg, u_apply, u_params, pool, EPS, KAPPA, **common)
    lat = latent_env(params, cfg, u_apply, u_params, pool, EPS, KAPPA, margin=MarginSpec(use_ood=False), **common)
    s = uni.reset(jax.random.PRNGKey(2), 32)
    a = jnp.zeros(32, jnp.int32)
    _, tr_u = uni.step(s, a, jax.random.PRNGKey(3))
    _, tr_l = lat.step(s, a, jax.random.PRNGKey(3))
    inside = np.asarray(s.inner["priv"][:, 0] < 0.0)
    # where the mask is off, UNISafe's margin equals LatentSafe's l_z; where on, the OOD term dominates
    np.testing.assert_allclose(np.asarray(tr_u.margin)[~inside], np.asarray(tr_l.margin)[~inside], atol=1e-6)
    assert np.all(np.asarray(tr_u.margin)[inside] < -1.0)
    assert np.all(np.abs(np.asarray(tr_l.margin)) <= 1.0)


def test_leaving_the_box_is_terminal_with_a_safe_margin(wm):
    """Privileged exit (e.g. the Dubins box): the transition out is terminal with margin +1 and the
    rollout restarts from the pool -- imagination never continues on latents outside the data."""
    cfg, params = wm
    x0 = jnp.linspace(0.0, 0.9, 16)
    priv = jnp.stack([x0, jnp.zeros(16)], -1)
    pool = _pool(cfg, priv=priv)
    u_params = {"w": jnp.float32(100.0)}           # every in-box transition OOD: margin -kappa
    env = latent_env(params, cfg, u_apply, u_params, pool, EPS, KAPPA, horizon=20, discrete_actions=jnp.eye(3),
                     sample=False, priv_step=lambda p, a: p.at[:, 0].add(0.5),
                     priv_mask=lambda p: p[:, 0] <= 1.0, priv_terminal=lambda p: p[:, 0] > 1.0)
    s = env.reset(jax.random.PRNGKey(2), 32)
    s1, tr = env.step(s, jnp.zeros(32, jnp.int32), jax.random.PRNGKey(3))
    left = np.asarray(s.inner["priv"][:, 0] + 0.5 > 1.0)
    assert left.any() and (~left).any()
    np.testing.assert_array_equal(np.asarray(tr.terminal), left)
    np.testing.assert_array_equal(np.asarray(tr.done), left)
    np.testing.assert_allclose(np.asarray(tr.margin)[left], 1.0)
    assert np.all(np.asarray(tr.margin)[~left] <= -KAPPA + 1e-6)
    # the rollouts that left were reset to pool states (t = 0, in-box privileged state)
    assert np.all(np.asarray(s1.t)[left] == 0) and np.all(np.asarray(s1.inner["priv"][:, 0])[left] <= 0.9 + 1e-6)
    # without priv_terminal (the old behaviour) the same rollouts would continue outside the box
    old = latent_env(params, cfg, u_apply, u_params, pool, EPS, KAPPA, horizon=20, discrete_actions=jnp.eye(3),
                     sample=False, priv_step=lambda p, a: p.at[:, 0].add(0.5), priv_mask=lambda p: p[:, 0] <= 1.0)
    s1_old, tr_old = old.step(s, jnp.zeros(32, jnp.int32), jax.random.PRNGKey(3))
    assert not bool(tr_old.terminal.any()) and np.all(np.asarray(s1_old.inner["priv"][:, 0])[left] > 1.0)


def test_world_model_filter_end_to_end(wm):
    from unisafe_jax.filter import FilterConfig, init_filter_state, make_safety_filter, world_model_fns
    from unisafe_jax.reachability import ddqn
    from unisafe_jax.world_model import initial_state

    cfg, params = wm
    qcfg = ddqn.DDQNConfig(hidden=(16,))
    from unisafe_jax.reachability.networks import QNetwork
    qp = QNetwork(hidden=(16,), num_actions=3).init(jax.random.PRNGKey(0), jnp.zeros((1, 8 + cfg.deter)))["params"]
    fns = world_model_fns(cfg, u_apply, "ddqn", qcfg, discrete_actions=jnp.eye(3))
    f = make_safety_filter(fns, FilterConfig(delta=0.0, epsilon=1e9),
                           {"vec": ((4,), jnp.float32)})
    p = {"wm": params, "u": {"w": jnp.float32(0.0)}, "q": qp}
    st = init_filter_state(initial_state(cfg, (4,)), 3)
    obs = {"vec": jnp.ones((4, 4), jnp.float32).at[3, 0].set(jnp.nan)}
    a_exec, st, info = f(p, st, obs, jnp.zeros(4, jnp.int32))
    assert not bool(info["halted"][:3].any()) and bool(info["halted"][3]) and bool(info["invalid"][3])
    q_all = ddqn.q_values(qp, qcfg, 3, get_feat(st.latent))[:3]
    expect = np.where(np.asarray(q_all[:, 0]) > 0.0, 0, np.asarray(jnp.argmax(q_all, -1)))
    np.testing.assert_array_equal(np.asarray(a_exec)[:3], expect)


def test_action_dims_hold_the_rest_at_the_starts_data_action(wm):
    """Block task (issue 30): the solver sets the first action_dims world-model dimensions; the others
    (the gripper) stay at the start's data command for the whole rollout."""
    from unisafe_jax.world_model import initial_state

    cfg, params = wm
    pool = _pool(cfg)
    data_a = jnp.tile(jnp.array([[0.0, 0.0, 0.7]]), (16, 1)).at[::2, 2].set(-0.4)
    pool = pool.replace(action=data_a)
    env = latent_env(params, cfg, u_apply, {"w": jnp.float32(0.5)}, pool, EPS, KAPPA, horizon=5, sample=False,
                     action_dims=2)
    assert env.action_dim == 2 and not env.discrete
    s = env.reset(jax.random.PRNGKey(2), 8)
    hold = np.asarray(s.inner["action"])[:, 2]
    a = jnp.full((8, 2), 0.3)
    for k in range(2):
        z = initial_state(cfg, (8,)).replace(stoch=s.inner["stoch"], deter=s.inner["deter"])
        full = jnp.concatenate([a, jnp.asarray(hold)[:, None]], -1)
        s, tr = env.step(s, a, jax.random.PRNGKey(3 + k))
        prior = img_step(params, cfg, z, full, jax.random.PRNGKey(0), sample=False)
        np.testing.assert_allclose(np.asarray(tr.next_obs), np.asarray(get_feat(prior)), atol=1e-5)
        u = 0.5 * jnp.mean(get_feat(z) ** 2, -1) + full[:, 2]            # the toy u reads the held dim
        np.testing.assert_allclose(np.asarray(tr.margin), np.asarray(jnp.minimum(
            failure_margin(params, cfg, get_feat(prior)), KAPPA * jnp.clip(EPS - u, -1, 1))), atol=1e-5)
    with pytest.raises(ValueError, match="data's actions"):
        latent_env(params, cfg, u_apply, {"w": jnp.float32(0.5)}, _pool(cfg), EPS, KAPPA, action_dims=2)


def test_default_imagination_is_the_prior_mean(wm):
    """Issue 30 (latent_kind): by default the value trains on prior MEANS, the kind eps_hat is calibrated
    on (posterior means) -- two different step keys give the same imagined latent; sample=True differs."""
    import types

    from unisafe_jax.latent_kind import IMAGINATION_SAMPLE
    from unisafe_jax.reachability import api as R

    cfg, params = wm
    model = types.SimpleNamespace(config=cfg, params=params)
    assert IMAGINATION_SAMPLE is False
    outs = {}
    for sample in (None, True):
        env, info = R.make_env(R.ReachabilityConfig(variant="latentsafe", sample=sample), model, None, _pool(cfg),
                               discrete=True)
        s = env.reset(jax.random.PRNGKey(2), 8)
        a = jnp.zeros((8,), jnp.int32)
        outs[sample] = [np.asarray(env.step(s, a, jax.random.PRNGKey(k))[1].next_obs) for k in (3, 4)]
        assert info["imagination_sample"] is bool(sample)
    np.testing.assert_allclose(outs[None][0], outs[None][1])
    assert np.abs(outs[True][0] - outs[True][1]).max() > 1e-3


def test_reachability_config_checks_start_epsilon():
    from unisafe_jax.reachability.api import ReachabilityConfig

    assert ReachabilityConfig(variant="unisafe", start_epsilon=4.6).start_epsilon == 4.6
    with pytest.raises(ValueError, match="start_epsilon must be finite"):
        ReachabilityConfig(variant="unisafe", start_epsilon=float("inf"))
    with pytest.raises(ValueError, match="has none"):
        ReachabilityConfig(variant="latentsafe", start_epsilon=4.6)


def test_fit_seeds_refuses_one_start_epsilon_for_several_seeds():
    from unisafe_jax.reachability.api import ReachabilityConfig, fit_seeds

    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])
    with pytest.raises(ValueError, match="fit the seeds one by one"):
        fit_seeds(ReachabilityConfig(variant="unisafe", start_epsilon=4.0), keys, [None, None], None, [None, None])
