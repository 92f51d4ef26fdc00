"""LOMPO's parts against closed forms: SAC's return target on a bandit and on a truncated constant
reward, the penalised reward of the imagination env, and the latent policy against ``observe``."""

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.offline_rl.latent_policy import LatentActorPolicy
from unisafe_jax.offline_rl.lompo import LompoConfig, TaskPolicy, penalized_env, sac_config
from unisafe_jax.offline_rl.reward import RewardConfig, RewardMLP, RewardModel
from unisafe_jax.reachability import sac
from unisafe_jax.reachability.bellman import return_target
from unisafe_jax.reachability.env import ImaginationEnv
from unisafe_jax.reachability.imagination import StartPool


def test_return_target_closed_form():
    y = return_target(jnp.array([1.0, 2.0]), jnp.array([10.0, 10.0]), 0.9, jnp.array([False, True]))
    np.testing.assert_allclose(np.asarray(y), [1.0 + 9.0, 2.0])
    with pytest.raises(ValueError, match="differ"):
        return_target(jnp.zeros(2), jnp.zeros(3), 0.9, False)
    with pytest.raises(ValueError, match="target"):
        sac.SACConfig(target="reward")


def _const_env(reward_fn, terminal: bool, horizon: int):
    """One constant observation; reward_fn(action (B, A)) -> (B,)."""
    def reset(p, key, b):
        return jnp.zeros((b, 1))

    def step(p, inner, action, key):
        return inner, reward_fn(action), jnp.full(action.shape[:1], terminal), {}
    return ImaginationEnv(params={}, reset_fn=reset, obs_fn=lambda p, s: s, step_fn=step, obs_dim=1,
                          horizon=horizon, action_dim=1, time_limit="bootstrap")   # a truncation, as lompo's env


SMALL = dataclasses.replace(sac.PRESETS["smoke"], target="return", num_updates=2000, chunk_updates=1000,
                            gamma_start=0.5, gamma_end=0.5, batch_size=128, num_envs=32)


def test_sac_return_target_finds_the_bandit_optimum():
    # terminal every step: Q(a) = r(a) = -(a - 0.3)^2, so the actor's mean action -> 0.3
    env = _const_env(lambda a: -(a[:, 0] - 0.3) ** 2, terminal=True, horizon=5)
    cfg = dataclasses.replace(SMALL, auto_alpha=False, init_alpha=1e-3)
    state, _, _ = sac.sac_train(cfg, env, jax.random.PRNGKey(0), progress=False)
    a = float(sac.safe_action(state.actor_params, cfg, env, jnp.zeros((1, 1)))[0, 0])
    assert a == pytest.approx(0.3, abs=0.08)
    # Q where the replay has data: the uniform warm-up actions and the actor's own (away from the
    # optimum the buffer holds only the warm-up, so Q is checked at the actor's action and one far one)
    q = sac.q_value(state.critic_params, cfg, jnp.zeros((2, 1)), jnp.array([[-0.5], [a]]))
    np.testing.assert_allclose(np.asarray(q), [-0.64, -(a - 0.3) ** 2], atol=0.08)


def test_sac_return_target_bootstraps_through_time_limits():
    # reward 1 every step, never terminal, gamma 0.5: a truncation bootstraps, so Q = 1 / (1 - 0.5) = 2
    env = _const_env(lambda a: jnp.ones(a.shape[:1]), terminal=False, horizon=3)
    cfg = dataclasses.replace(SMALL, auto_alpha=False, init_alpha=1e-3)
    state, _, _ = sac.sac_train(cfg, env, jax.random.PRNGKey(1), progress=False)
    q = sac.q_value(state.critic_params, cfg, jnp.zeros((4, 1)), jnp.linspace(-1, 1, 4)[:, None])
    np.testing.assert_allclose(np.asarray(q), 2.0, atol=0.1)


def test_sac_soft_return_target_adds_the_entropy_bonus():
    # reward 1, gamma 0.5, fixed alpha 0.5, entropy in the target: the actor maximises entropy (Q does
    # not depend on the action), so V' = Q - alpha E[log pi] and Q = (1 - gamma alpha E[log pi]) / (1 - gamma)
    # with -E[log pi] the entropy of a near-uniform tanh-Gaussian on [-1, 1] (at most log 2): Q in (2, 2.35]
    env = _const_env(lambda a: jnp.ones(a.shape[:1]), terminal=False, horizon=3)
    cfg = dataclasses.replace(SMALL, auto_alpha=False, init_alpha=0.5, entropy_in_target=True, num_updates=3000)
    state, hist, _ = sac.sac_train(cfg, env, jax.random.PRNGKey(2), progress=False)
    ent = hist[-1]["entropy"]
    q = np.asarray(sac.q_value(state.critic_params, cfg, jnp.zeros((4, 1)), jnp.linspace(-0.9, 0.9, 4)[:, None]))
    assert 0.4 < ent <= np.log(2.0) + 0.02, ent
    np.testing.assert_allclose(q, (1.0 + 0.5 * 0.5 * ent) / 0.5, atol=0.1)
    assert q.min() > 2.1


def test_a_return_critic_is_refused_as_a_safety_value():
    from unisafe_jax.filter import world_model_fns
    from unisafe_jax.reachability.api import ReachabilityConfig, _ActionSpace, resolve_solver

    with pytest.raises(ValueError, match="safety value"):
        world_model_fns(None, lambda p, z, a: z[:, 0], "sac", SMALL, env=_ActionSpace(1))
    with pytest.raises(ValueError, match="safety target"):
        resolve_solver(ReachabilityConfig(solver="sac", solver_config=SMALL), False, 1)


def _smoke_world_model(action_dim=3):
    from unisafe_jax.world_model import init_world_model, world_model_preset

    spec = (("front", (16, 16, 3), "uint8"), ("ee_pose", (7,), "float32"))
    cfg = world_model_preset("smoke", spec, action_dim, cnn_depth=4)
    return SimpleNamespace(config=cfg, params=init_world_model(cfg, jax.random.PRNGKey(0)))


def test_penalized_env_reward_is_r_hat_minus_lambda_u_over_s():
    from unisafe_jax.world_model import feat_dim, get_feat, img_step, initial_state

    wm = _smoke_world_model()
    f = feat_dim(wm.config)
    rcfg = RewardConfig(hidden=(8,))
    r_params = RewardMLP(rcfg.hidden).init(jax.random.PRNGKey(2), jnp.zeros((1, f)), jnp.zeros((1, 3)))["params"]
    head = RewardModel(rcfg, r_params, mean=1.5, std=2.0)
    unc = SimpleNamespace(pure=lambda p, z, a: p["w"] * jnp.sum(a ** 2, -1), params={"w": jnp.float32(3.0)},
                          score_scale=0.5)
    z0 = initial_state(wm.config, (4,))
    pool = StartPool(stoch=z0.stoch + 0.1, deter=z0.deter + jnp.arange(4.0)[:, None] * 0.01)
    env = penalized_env(wm, unc, head, pool, penalty=0.25, horizon=7)
    inner = {"stoch": pool.stoch, "deter": pool.deter}
    a = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, -0.5, 0.0], [1.0, 1.0, 1.0]])
    key = jax.random.PRNGKey(3)
    nxt, r_pen, terminal, info = env.step_fn(env.params, inner, a, key)
    feat = jnp.concatenate([pool.stoch, pool.deter], -1)
    # by hand: the head in reward units, u = 3 |a|^2, penalty 0.25 u / 0.5
    r_hat = RewardMLP(rcfg.hidden).apply({"params": r_params}, feat, a) * 2.0 + 1.5
    u = 3.0 * np.sum(np.asarray(a) ** 2, -1)
    np.testing.assert_allclose(np.asarray(r_pen), np.asarray(r_hat) - 0.25 * u / 0.5, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(info["penalty"]), 0.5 * u, rtol=1e-6)
    assert not np.asarray(terminal).any()
    prior = img_step(wm.params, wm.config, z0.replace(stoch=pool.stoch, deter=pool.deter), a, key, True)
    np.testing.assert_allclose(np.asarray(nxt["deter"]), np.asarray(prior.deter), rtol=1e-6)
    assert env.obs_dim == f and env.action_dim == 3
    np.testing.assert_allclose(np.asarray(env.obs_fn(env.params, inner)), np.asarray(get_feat(z0.replace(
        stoch=pool.stoch, deter=pool.deter))), rtol=1e-6)
    with pytest.raises(ValueError, match="needs an uncertainty"):
        penalized_env(wm, None, head, pool, penalty=0.5)


def test_lompo_config_checks_and_sac_settings():
    sc = sac_config(LompoConfig(updates=123, gamma=0.95))
    assert sc.target == "return" and sc.entropy_in_target and sc.num_updates == 123
    assert sc.gamma_start == sc.gamma_end == 0.95
    for bad in (dict(penalty=-1.0), dict(horizon=0), dict(gamma=1.0), dict(preset="huge")):
        with pytest.raises(ValueError):
            LompoConfig(**bad)


def test_latent_policy_follows_the_executed_actions_like_observe():
    """Stepping the policy through two episodes back to back gives actor(feat) of ``observe``'s
    posterior, with the previous action read from the env (what was executed), not from the policy's
    own proposals, and the posterior restarted where the second episode begins (t = 0 there, although
    the carry and ``last_action`` still hold the first episode's)."""
    from unisafe_jax.world_model import get_feat, observe

    wm = _smoke_world_model()
    rng = np.random.default_rng(0)
    t = 5
    obs = {"front": rng.integers(0, 255, size=(1, t, 16, 16, 3)).astype(np.uint8),
           "ee_pose": rng.normal(size=(1, t, 7)).astype(np.float32)}
    executed = rng.uniform(-1, 1, size=(1, t, 3)).astype(np.float32)   # action after obs t
    actor = lambda p, feat: jnp.tanh(feat[:, :3] * p["w"])
    pol = LatentActorPolicy(wm.config, actor, obs_keys=("front", "ee_pose"))
    params = {"wm": wm.params, "actor": {"w": jnp.float32(0.7)}}
    carry = pol.init(None, None)
    got = []
    start2 = 3                                   # the second episode begins at index 3
    for i in range(t):
        last = executed[0, i - 1] if i else np.zeros(3, np.float32)      # stale at i = start2, on purpose
        ti = i if i < start2 else i - start2
        state = SimpleNamespace(obs={k: jnp.asarray(v[0, i]) for k, v in obs.items()},
                                info={"t": jnp.int32(ti), "last_action": jnp.asarray(last)})
        carry, a = pol.act(carry, state, params)
        got.append(np.asarray(a))
    is_first = np.zeros((1, t), bool)
    is_first[0, [0, start2]] = True
    post, _ = observe(wm.params, wm.config, {k: jnp.asarray(v) for k, v in obs.items()}, jnp.asarray(executed),
                      jnp.asarray(is_first), jax.random.PRNGKey(0), sample=False)
    want = np.asarray(actor(params["actor"], get_feat(post)[0]))
    np.testing.assert_allclose(np.stack(got), want, rtol=1e-4, atol=1e-5)
    # and the restart matters: a run that never restarts differs at the second episode
    no_restart, _ = observe(wm.params, wm.config, {k: jnp.asarray(v) for k, v in obs.items()},
                            jnp.asarray(executed), jnp.asarray(is_first & (np.arange(t) == 0)),
                            jax.random.PRNGKey(0), sample=False)
    other = np.asarray(actor(params["actor"], get_feat(no_restart)[0]))
    assert np.abs(other[start2:] - want[start2:]).max() > 1e-3


def test_task_policy_save_load(tmp_path):
    env = _const_env(lambda a: -a[:, 0] ** 2, terminal=True, horizon=2)
    cfg = dataclasses.replace(SMALL, num_updates=10, chunk_updates=10)
    state = sac.sac_init(cfg, env, jax.random.PRNGKey(0))
    pol = TaskPolicy(cfg, {"actor": state.actor_params, "critic": state.critic_params}, 1, 0.5, {"x": 1})
    back = TaskPolicy.load(pol.save(tmp_path / "p"))
    obs = jnp.linspace(-1, 1, 6)[:, None]
    np.testing.assert_allclose(np.asarray(back.act(obs)), np.asarray(pol.act(obs)), rtol=1e-6)
    assert back.solver_config == cfg and back.penalty == 0.5
