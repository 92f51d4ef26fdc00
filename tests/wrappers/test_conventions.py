"""Issue 31: the wrappers speak brax / gymnasium -- filter rates in brax ``state.metrics`` (logged by
brax's evaluation wrapper), ``info["cost"]`` with one meaning in both wrappers, HALT as truncation,
NaN task actions as invalid input, one set of info names, the task checked against a saved filter's
manifest, a registered gymnasium Dubins env and a vector-env path with one batched filter call."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig
from unisafe_jax.filter import save_filter
from unisafe_jax.wrappers import BraxSafetyFilter
from unisafe_jax.wrappers._actions import INFO_NAMES

from tests.conftest import SIZE
from tests.wrappers.conftest import make_filter

gym = pytest.importorskip("gymnasium")

B = 4


@pytest.fixture(scope="module")
def env():
    return DubinsEnv(DubinsEnvConfig(image_size=SIZE))


def test_brax_rates_are_in_metrics_and_brax_eval_logs_them(dubins_parts, env):
    from brax.envs.wrappers.training import EvalWrapper, wrap

    flt = make_filter(dubins_parts, epsilon=-1e30)                  # HALT at every step
    env_t = EvalWrapper(wrap(BraxSafetyFilter(env, flt), episode_length=5, action_repeat=1))
    state = jax.jit(env_t.reset)(jax.random.split(jax.random.PRNGKey(0), B))
    for k in ("filter_allowed", "filter_intervened", "filter_halted", "filter_invalid"):
        assert k in state.metrics
    state = jax.jit(env_t.step)(state, jax.nn.one_hot(jnp.arange(B) % 3, 3))
    np.testing.assert_array_equal(state.metrics["filter_halted"], 1.0)
    episode = state.info["eval_metrics"].episode_metrics           # what brax's evaluator reports
    np.testing.assert_array_equal(episode["filter_halted"], 1.0)
    np.testing.assert_array_equal(episode["filter_allowed"], 0.0)


def test_cost_means_the_filter_overrode_in_both_wrappers(dubins_parts, env):
    from tests.wrappers.test_gym_wrapper import NumpyDubins

    for epsilon, want in ((-1e30, 1.0), (1e30, 0.0)):              # HALT everywhere / (delta -1e9) allow everywhere
        flt = make_filter(dubins_parts, delta=-1e9 if want == 0.0 else None, epsilon=epsilon)
        w = BraxSafetyFilter(env, flt)
        s = jax.jit(jax.vmap(w.step))(jax.jit(jax.vmap(w.reset))(jax.random.split(jax.random.PRNGKey(1), B)),
                                      jax.nn.one_hot(jnp.zeros(B, int), 3))
        np.testing.assert_array_equal(s.info["cost"], want)
        assert "env_cost" in s.info                                   # DubinsEnv's own cost (= failure), kept
        g = GymSafetyFilter(NumpyDubins(), flt, obs_fn=lambda o: {"image": o})
        _, info0 = g.reset(seed=0)
        _, _, _, _, info = g.step(0)
        assert info["cost"] == want and info0["cost"] == 0.0


from unisafe_jax.wrappers.gym import GymSafetyFilter, GymVectorSafetyFilter  # noqa: E402


def test_one_set_of_info_names_across_filter_brax_and_gym(dubins_parts, env):
    from tests.wrappers.test_gym_wrapper import NumpyDubins

    flt = make_filter(dubins_parts)
    _, _, d = flt(flt.init(1), {"image": jnp.zeros((1, SIZE, SIZE, 3), jnp.uint8)}, jnp.array([0]))
    assert {f"filter_{k}" for k in d if k != "safe_action"} <= set(INFO_NAMES)
    w = BraxSafetyFilter(env, flt)
    s0 = w.reset(jax.random.PRNGKey(0))
    s1 = w.step(s0, jax.nn.one_hot(0, 3))
    g = GymSafetyFilter(NumpyDubins(), flt, obs_fn=lambda o: {"image": o})
    _, r_info = g.reset(seed=0)
    _, _, _, _, g_info = g.step(0)
    for names in (set(s0.info), set(s1.info), set(g_info)):
        assert set(INFO_NAMES) <= names
    assert set(INFO_NAMES) - {"filter_task_action", "filter_action"} <= set(r_info)   # reset reports them too


def test_nan_task_scores_are_invalid_input(dubins_parts, env):
    flt = make_filter(dubins_parts, delta=-1e9, epsilon=1e30)       # would allow anything valid
    w = BraxSafetyFilter(env, flt)
    s = jax.jit(jax.vmap(w.reset))(jax.random.split(jax.random.PRNGKey(2), 2))
    s = jax.jit(jax.vmap(w.step))(s, jnp.array([[jnp.nan, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    np.testing.assert_array_equal(s.info["filter_invalid"], [1.0, 0.0])
    np.testing.assert_array_equal(s.info["filter_halted"], [1.0, 0.0])
    np.testing.assert_array_equal(s.info["filter_allowed"], [0.0, 1.0])

    class BoxDubins(gym.Wrapper):                                  # the same car with Box(3) score actions
        action_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)

        def step(self, a):
            return self.env.step(int(np.argmax(a)))

    from tests.wrappers.test_gym_wrapper import NumpyDubins
    g = GymSafetyFilter(BoxDubins(NumpyDubins()), flt, obs_fn=lambda o: {"image": o})
    g.reset(seed=0)
    _, _, _, truncated, info = g.step(np.array([np.nan, 0.0, 0.0], np.float32))
    assert info["filter_invalid"] and info["filter_halted"] and truncated


@pytest.fixture(scope="module")
def obstacle_filter(dubins_parts, tmp_path_factory):
    d = tmp_path_factory.mktemp("flt") / "filter"
    save_filter(d, *dubins_parts, task={"env": "dubins", "failure": "obstacle"})
    from unisafe_jax.filter import load_filter
    return d, load_filter(d)


def test_wrappers_and_example_refuse_a_filter_of_another_task(obstacle_filter, tmp_path):
    import unisafe_jax.envs.dubins_gym  # noqa: F401
    from tests.wrappers.test_example import _load

    d, flt = obstacle_filter
    bands = DubinsEnv(DubinsEnvConfig(image_size=SIZE, failure="bands"))
    with pytest.raises(ValueError, match="trained for failure set 'obstacle'.*'bands'"):
        BraxSafetyFilter(bands, flt)
    with pytest.raises(ValueError, match="trained for failure set 'obstacle'"):
        GymSafetyFilter(gym.make("unisafe_jax/Dubins-v0", image_size=SIZE, failure="bands"), flt,
                        obs_fn=lambda o: {"image": o})
    BraxSafetyFilter(DubinsEnv(DubinsEnvConfig(image_size=SIZE)), flt)           # its own task: fine
    with pytest.raises(ValueError, match="trained for failure set 'obstacle'"):
        _load().main(["--preset", "smoke", "--filter", str(d), "--failure", "bands", "--out", str(tmp_path / "ex")])
    assert not (tmp_path / "ex").exists()                          # refused before any write


def test_registered_dubins_env_and_a_vector_env_with_one_filter_call_per_step(obstacle_filter):
    import unisafe_jax.envs.dubins_gym  # noqa: F401

    _, flt = obstacle_filter
    n = 3
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("unisafe_jax/Dubins-v0", image_size=SIZE)] * n)
    venv = GymVectorSafetyFilter(envs, flt, obs_fn=lambda o: {"image": o})
    calls = []
    decide = venv._decide
    venv._decide = lambda *a: calls.append(1) or decide(*a)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (n, SIZE, SIZE, 3) and obs.dtype == np.uint8 and info["cost"].shape == (n,)
    ref = flt.init(n)
    for t in range(4):
        a = np.array([0, 1, 2])[:n]
        _, ref, d = flt(ref, {"image": jnp.asarray(obs)}, jnp.asarray(a, jnp.int32))
        obs, reward, term, trunc, info = venv.step(a)
        assert len(calls) == t + 1                                 # one batched call for all n envs
        if t == 0:                                                 # no episode restarted yet: same decisions
            np.testing.assert_array_equal(info["filter_halted"], np.asarray(d["halted"]))
            np.testing.assert_allclose(info["filter_q_task"], np.asarray(d["q_task"]), rtol=1e-5, atol=1e-6)
        assert info["filter_action"].shape == (n,) and reward.shape == (n,)
        if (term | trunc).any():
            break


def test_vector_halt_is_a_truncation_and_the_env_restarts(dubins_parts):
    import unisafe_jax.envs.dubins_gym  # noqa: F401

    flt = make_filter(dubins_parts, epsilon=-1e30)                  # HALT everywhere
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("unisafe_jax/Dubins-v0", image_size=SIZE)] * 2)
    venv = GymVectorSafetyFilter(envs, flt, obs_fn=lambda o: {"image": o})
    venv.reset(seed=0)
    _, _, term, trunc, info = venv.step(np.array([0, 1]))
    assert trunc.all() and not term.any() and info["filter_halted"].all() and (info["cost"] == 1.0).all()
    obs, reward, term, trunc, info = venv.step(np.array([0, 1]))
    assert info["filter_new_episode"].all() and (reward == 0).all()  # restarted, as gymnasium's NEXT_STEP
    assert not info["filter_halted"].any()
