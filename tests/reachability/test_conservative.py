import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.reachability.conservative import (cql_penalty_continuous, cql_penalty_discrete,
                                                   get_variant, select_value_threshold)


def test_cql_discrete_hand_example():
    q = jnp.array([[0.0, np.log(3.0)], [1.0, 1.0]])
    a = jnp.array([0, 1])
    # row 0: log(1 + 3) - 0 ; row 1: log(2 e) - 1 = log 2
    expected = 0.5 * (np.log(4.0) + np.log(2.0))
    np.testing.assert_allclose(float(cql_penalty_discrete(q, a)), expected, rtol=1e-6)


def test_cql_discrete_zero_only_when_data_action_dominates():
    q = jnp.array([[10.0, -10.0, -10.0]])
    assert float(cql_penalty_discrete(q, jnp.array([0]))) < 1e-6
    assert float(cql_penalty_discrete(q, jnp.array([1]))) > 19.0


def test_cql_continuous_matches_integral():
    # Q(a) = a on [-1, 1]: log int exp(a) da = log(e - 1/e); Monte Carlo with uniform actions
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, size=(20000, 1))
    q_u = jnp.asarray(a)                    # (N, B=1)
    q_data = jnp.array([0.25])
    pen = float(cql_penalty_continuous(q_u, q_data, action_dim=1))
    np.testing.assert_allclose(pen, np.log(np.e - 1 / np.e) - 0.25, atol=0.01)


def test_select_value_threshold():
    v = [-0.5, -0.1, 0.2, 0.3, 0.6, 0.9]
    safe = [False, False, False, True, True, True]
    delta, bacc = select_value_threshold(v, safe)
    assert 0.2 < delta < 0.3 and bacc == 1.0
    # a mixed case: best split keeps 2/3 + 3/3
    delta, bacc = select_value_threshold([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [False, True, False, True, True, True])
    assert bacc == pytest.approx(max(0.5 * (4 / 4 + 1 / 2), 0.5 * (3 / 4 + 2 / 2)))
    with pytest.raises(ValueError, match="both classes"):
        select_value_threshold([0.1, 0.2], [True, True])


def test_variants():
    assert get_variant("unisafe").use_ood and get_variant("unisafe").use_lz
    assert not get_variant("latentsafe").use_ood
    assert not get_variant("cql").imagination and get_variant("combo").imagination
    with pytest.raises(ValueError, match="unknown variant"):
        get_variant("nope")


# --- COMBO on a toy problem ------------------------------------------------------------------

def _toy_env():
    """1-D state x in [-1, 1], obs [x]; actions {0, 1, 2} move x by -0.1, 0, +0.1; margin 0.5 always."""
    import jax

    from unisafe_jax.reachability.env import ImaginationEnv

    def reset_fn(p, key, b):
        return {"x": jax.random.uniform(key, (b,), minval=-1.0, maxval=1.0)}

    def step_fn(p, inner, a, key):
        x = jnp.clip(inner["x"] + 0.1 * (a.astype(jnp.float32) - 1.0), -1.0, 1.0)
        return {"x": x}, jnp.full(x.shape, 0.5), jnp.zeros(x.shape, bool), {}

    return ImaginationEnv(params={}, reset_fn=reset_fn, obs_fn=lambda p, i: i["x"][:, None], step_fn=step_fn,
                          obs_dim=1, horizon=10, num_actions=3)


def _toy_dataset(n=512):
    """Real transitions of a behaviour policy that only ever takes action 0."""
    from unisafe_jax.reachability.env import Transition

    x = jnp.linspace(-0.9, 0.9, n)
    return Transition(obs=x[:, None], action=jnp.zeros(n, jnp.int32), margin=jnp.full((n,), 0.5),
                      next_obs=(x - 0.1)[:, None], terminal=jnp.zeros(n, bool), done=jnp.zeros(n, bool))


def test_combo_is_conservative_on_out_of_data_actions():
    """COMBO (Yu et al. 2021) pushes Q down on model state-actions and up on dataset ones: at the
    dataset's states its Q of the never-taken actions falls below plain DDQN's, and below its own
    Q of the data action. The old rule (CQL penalty on imagined batches with the solver's own
    replay actions as the "data" action) did neither."""
    import dataclasses

    import jax

    from unisafe_jax.reachability import ddqn

    env, data = _toy_env(), _toy_dataset()
    base = dataclasses.replace(ddqn.PRESETS["smoke"], hidden=(32, 32), num_updates=1500, chunk_updates=1500,
                               gamma=0.9, batch_size=64)
    q = {}
    for mode in ("none", "combo"):
        cfg = dataclasses.replace(base, conservative=mode, cql_alpha=1.0)
        state, _, _ = ddqn.ddqn_train(cfg, env, jax.random.PRNGKey(0), progress=False,
                                      dataset=data if mode != "none" else None)
        q[mode] = np.asarray(ddqn.q_values(state.params, cfg, 3, data.obs))
    plain, combo = q["none"], q["combo"]
    assert np.ptp(plain.mean(0)) < 0.05                      # plain DDQN: every action worth about the same
    assert combo[:, 1:].mean() < plain[:, 1:].mean() - 0.1   # out-of-data actions pushed down
    assert combo[:, 0].mean() > combo[:, 1:].mean() + 0.1    # the data action keeps the most value


def test_conservative_modes_need_a_dataset():
    import jax

    from unisafe_jax.reachability import ddqn

    cfg = ddqn.DDQNConfig(conservative="combo", num_updates=10)
    with pytest.raises(ValueError, match="needs a dataset"):
        ddqn.ddqn_train(cfg, _toy_env(), jax.random.PRNGKey(0), progress=False)
    with pytest.raises(ValueError, match="conservative"):
        ddqn.DDQNConfig(conservative="bear")


def test_cql_delta_is_chosen_on_calibration_data(dubins_parts):
    """CQL / COMBO's filter threshold delta comes from calibration trajectories (the paper's rule):
    without them fit refuses before training; with one class only, delta cannot be chosen."""
    import dataclasses

    import jax

    from unisafe_jax.reachability import api as R
    from unisafe_jax.reachability.imagination import StartPool
    from unisafe_jax.world_model import stoch_dim

    wm, _, value = dubins_parts
    pool = StartPool(stoch=jax.numpy.zeros((8, stoch_dim(wm.config))), deter=jax.numpy.zeros((8, wm.config.deter)))
    with pytest.raises(ValueError, match="calibration trajectories"):
        R.fit(R.ReachabilityConfig(variant="cql", solver="ddqn", preset="smoke", updates=1), jax.random.PRNGKey(0),
              wm, None, pool, dataset=object(), calibration=None, progress=False)
    from tests.world_model.synthetic import moving_dot

    all_safe = moving_dot(4, t=8, size=16, seed=0)
    all_safe = dataclasses.replace(all_safe, label=np.ones_like(np.asarray(all_safe.label)))
    with pytest.raises(ValueError, match="both future-safe and doomed"):
        R._delta(value, wm, all_safe, jax.random.PRNGKey(1))


def test_cql_delta_is_chosen_on_q_of_the_data_action():
    """Issue 30: the filter thresholds Q(z, a_task), so delta is chosen on Q(z, a_data) of the calibration
    steps, not on V(z) = Q(z, pi(z)). Stubbed value: Q reads the action (it separates future-safe from
    doomed steps), V is constant (it cannot) -- only the Q-based choice separates them."""
    import types

    import jax
    import jax.numpy as jnp

    from unisafe_jax.data.trajectories import Trajectories
    from unisafe_jax.reachability import api as R

    n, t = 6, 5
    rng = np.random.default_rng(0)
    act = rng.uniform(0.2, 1.0, (n, t, 2)).astype(np.float32)
    label = np.ones((n, t), np.int8)
    label[:3, -1] = -1                                   # the first three trajectories end in a failure
    act[:3, :, 0] *= -1                                  # ... and their recorded actions have a[0] < 0
    traj = Trajectories(obs={"x": np.zeros((n, t, 1), np.float32)}, action=act, label=label,
                        state=np.zeros((n, t, 1), np.float32), is_first=np.arange(t)[None].repeat(n, 0) == 0,
                        is_last=np.arange(t)[None].repeat(n, 0) == t - 1, length=np.full(n, t, np.int32))
    wm = types.SimpleNamespace(encode=lambda tr, key: {"feat": np.zeros((n, t, 3), np.float32)})
    value = types.SimpleNamespace(discrete=False, q=lambda f, a: a[:, 0], value=lambda f: jnp.zeros(f.shape[:1]))
    delta, bacc, source = R._delta(value, wm, traj, jax.random.PRNGKey(0))
    assert bacc == pytest.approx(1.0) and "a_data" in source
    assert -0.2 <= delta < 0.2 + 1e-6
