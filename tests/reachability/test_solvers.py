"""DDQN / SAC on the privileged Dubins car (coarse, short) against the grid ground truth."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.groundtruth.grid import solve_dubins
from unisafe_jax.metrics import binary_classification
from unisafe_jax.reachability import ddqn, privileged, sac


@pytest.fixture(scope="module")
def gt():
    return solve_dubins("obstacle", grid=(21, 21, 16), refine=(2, 2))


def _grid_states(gt):
    X, Y, T = np.meshgrid(np.asarray(gt.x), np.asarray(gt.y), np.asarray(gt.theta), indexing="ij")
    return jnp.asarray(np.stack([X, Y, T], -1).reshape(-1, 3))


def test_ddqn_privileged_beats_chance(gt, tmp_path):
    env = privileged.dubins_env("obstacle", discrete=True, horizon=20)
    cfg = dataclasses.replace(ddqn.PRESETS["smoke"], num_updates=3000, chunk_updates=1500, batch_size=128,
                              num_envs=64, eps_decay_fraction=0.3)
    state, hist, _ = ddqn.ddqn_train(cfg, env, jax.random.PRNGKey(0), workdir=tmp_path / "ck", progress=False,
                                       ckpt_interval_s=0.0)
    assert int(state.updates) == 3000 and np.isfinite(hist[-1]["loss"])
    s = _grid_states(gt)
    v = ddqn.value(state.params, cfg, 3, privileged.features(s))
    v = jnp.minimum(v, jnp.hypot(s[:, 0], s[:, 1]) - 0.5)
    m = binary_classification(np.asarray(v > 0), np.asarray(gt.values).reshape(-1) > 0)
    assert m["balanced_accuracy"] > 0.85, m

    # resume: drop the final checkpoint; training restarts from update 1500, runs one chunk
    import shutil
    shutil.rmtree(tmp_path / "ck" / "checkpoints" / "3000")
    state2, hist2, _ = ddqn.ddqn_train(cfg, env, jax.random.PRNGKey(0), workdir=tmp_path / "ck", progress=False,
                                       ckpt_interval_s=0.0)
    assert int(state2.updates) == 3000 and len(hist2) == 1 and hist2[0]["updates"] == 3000


def test_sac_twin_critics_are_separate_and_train():
    env = privileged.dubins_env("obstacle", discrete=False, horizon=30)
    cfg = dataclasses.replace(sac.PRESETS["smoke"], num_updates=50, chunk_updates=50)
    state = sac.sac_init(cfg, env, jax.random.PRNGKey(0))
    leaves = jax.tree_util.tree_leaves(state.critic_params)
    assert all(l.shape[0] == 2 for l in leaves)
    kernels = [l for l in leaves if l.ndim == 3]
    assert all(not np.allclose(np.asarray(l[0]), np.asarray(l[1])) for l in kernels)
    state, m = sac.sac_train_chunk(cfg, env, state, 50)
    assert all(np.isfinite(float(v)) for v in m.values())
    # after training the critics still differ and both moved
    obs = privileged.features(jnp.array([[0.8, 0.0, np.pi], [0.0, 0.9, 0.0]]))
    q = sac.twin_q(state.critic_params, cfg, obs, jnp.zeros((2, 1)))
    assert q.shape == (2, 2) and not np.allclose(np.asarray(q[0]), np.asarray(q[1]))
    a = sac.safe_action(state.actor_params, cfg, env, obs)
    assert a.shape == (2, 1) and np.all(np.abs(np.asarray(a)) < 1)


def test_gamma_schedule_endpoints():
    """The old schedule, kept as an option: log-linear 0.85 -> 0.9999 over the first half."""
    cfg = sac.SACConfig(num_updates=1000, gamma_anneal_fraction=0.5, gamma_schedule="loglinear")
    g = [float(sac.gamma_schedule(cfg, t)) for t in (0, 250, 500, 1000)]
    assert g[0] == pytest.approx(0.85) and g[2] == pytest.approx(0.9999, abs=1e-6) and g[3] == g[2]
    assert g[0] < g[1] < g[2]


def test_gamma_schedule_default_is_the_authors_step_schedule():
    """Default (issue 30): the authors' StepLRMargin(0.85, period=4e3, goal=0.9999, decay=0.95), by hand:
    1 - gamma = 0.15 * 0.95 ** floor(k / 4000), ~0.988 after 200k updates; never beyond the goal."""
    cfg = sac.SACConfig()                                     # paper sizes: 200k updates
    assert cfg.gamma_schedule == "step" and sac.gamma_period(cfg) == 4000
    for k in (0, 3999, 4000, 8001, 100_000, 200_000):
        assert float(sac.gamma_schedule(cfg, k)) == pytest.approx(1 - 0.15 * 0.95 ** (k // 4000), abs=1e-6)
    assert float(sac.gamma_schedule(cfg, 200_000)) == pytest.approx(0.98846, abs=1e-4)
    assert float(sac.gamma_schedule(cfg, 10_000_000)) == pytest.approx(0.9999, abs=1e-7)   # the goal caps it
    # a smaller budget scales the period (num_updates / 50) and ends where the paper's run ends
    q = sac.SACConfig(num_updates=3000)
    assert sac.gamma_period(q) == 60
    assert float(sac.gamma_schedule(q, 3000)) == pytest.approx(float(sac.gamma_schedule(cfg, 200_000)), abs=1e-5)
    assert float(sac.gamma_schedule(dataclasses.replace(q, gamma_period=7), 14)) == pytest.approx(1 - 0.15 * 0.95 ** 2)
    with pytest.raises(ValueError, match="gamma_schedule"):
        sac.SACConfig(gamma_schedule="cosine")


def test_sac_safety_target_has_no_entropy_bonus_by_default():
    """The paper's critic target is (1 - g) l' + g min(l', max_a' Q): the soft value's entropy term is
    opt-in (entropy_in_target), so by default the critic loss does not depend on the temperature."""
    env = privileged.dubins_env("obstacle", discrete=False, horizon=30)
    cfg = sac.PRESETS["smoke"]
    assert cfg.entropy_in_target is False
    state = sac.sac_init(cfg, env, jax.random.PRNGKey(0))
    from unisafe_jax.reachability.replay import replay_sample
    batch = replay_sample(state.replay, jax.random.PRNGKey(1), 32)
    args = (cfg, env, state.critic_params, state.target_critic_params, state.actor_params)
    l1, _ = sac.critic_loss(*args, 0.01, batch, 0.9, jax.random.PRNGKey(2))
    l2, _ = sac.critic_loss(*args, 100.0, batch, 0.9, jax.random.PRNGKey(2))
    assert float(l1) == pytest.approx(float(l2))
    soft = dataclasses.replace(cfg, entropy_in_target=True)
    s1, _ = sac.critic_loss(soft, *args[1:], 0.01, batch, 0.9, jax.random.PRNGKey(2))
    s2, _ = sac.critic_loss(soft, *args[1:], 100.0, batch, 0.9, jax.random.PRNGKey(2))
    assert float(s1) != pytest.approx(float(s2))


def test_sac_safety_target_bootstraps_on_the_fallback_action_not_a_sample():
    """Default (issue 30): the critic's next action is pi_safe(z') = max_action tanh(mean), the action
    the filter executes, so the target is the same for every sampling key and equals the safety target
    computed by hand from the target critics at pi_safe(z'); ``target_action="sample"`` (standard SAC)
    depends on the key. The return target (LOMPO) keeps the sample by default."""
    from unisafe_jax.reachability.bellman import safety_target
    from unisafe_jax.reachability.replay import replay_sample

    env = privileged.dubins_env("obstacle", discrete=False, horizon=30)
    cfg = dataclasses.replace(sac.PRESETS["smoke"], max_action=0.5)
    assert sac.target_action(cfg) == "mean"
    assert sac.target_action(dataclasses.replace(cfg, target="return")) == "sample"
    with pytest.raises(ValueError, match="target_action"):
        dataclasses.replace(cfg, target_action="max")
    # a soft-value backup is over sampled next actions: the default follows it, "mean" with it is refused
    assert sac.target_action(dataclasses.replace(cfg, entropy_in_target=True)) == "sample"
    with pytest.raises(ValueError, match="entropy_in_target"):
        dataclasses.replace(cfg, entropy_in_target=True, target_action="mean")
    state = sac.sac_init(cfg, env, jax.random.PRNGKey(0))
    # a random, clearly non-zero target critic and a wide policy, so a sampled a' differs from the mean
    tc = jax.tree_util.tree_map(lambda x: x + 0.3 * jax.random.normal(jax.random.PRNGKey(5), x.shape),
                                state.target_critic_params)
    batch = replay_sample(state.replay, jax.random.PRNGKey(1), 64)
    args = (env, state.critic_params, tc, state.actor_params, 0.1, batch, 0.9)
    losses = [float(sac.critic_loss(cfg, *args, jax.random.PRNGKey(k))[0]) for k in (2, 3)]
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)
    a_next = sac.safe_action(state.actor_params, cfg, env, batch.next_obs)
    assert float(jnp.max(jnp.abs(a_next))) < 0.5
    y = safety_target(batch.margin, jnp.min(sac.twin_q(tc, cfg, batch.next_obs, a_next), 0), 0.9, batch.terminal)
    q = sac.twin_q(state.critic_params, cfg, batch.obs, batch.action)
    assert losses[0] == pytest.approx(float(jnp.sum(jnp.mean((q - y[None]) ** 2, 1))), rel=1e-5)
    samp = dataclasses.replace(cfg, target_action="sample")
    s = [float(sac.critic_loss(samp, *args, jax.random.PRNGKey(k))[0]) for k in (2, 3)]
    assert s[0] != pytest.approx(s[1], rel=1e-4)
