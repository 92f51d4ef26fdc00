"""GymSafetyFilter on a host-side (numpy) Dubins environment: same decisions as the filter, HALT
terminates, a wrong action space is refused."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import jax.numpy as jnp  # noqa: E402

from unisafe_jax.envs import dubins  # noqa: E402
from unisafe_jax.wrappers import GymSafetyFilter  # noqa: E402

from tests.conftest import SIZE
from tests.wrappers.conftest import make_filter  # noqa: E402


class NumpyDubins(gym.Env):
    """The Dubins car as a plain gymnasium env: Discrete(3) actions, image observations."""

    action_space = gym.spaces.Discrete(3)
    observation_space = gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.array([0.8, 0.0, np.pi], np.float32)          # heading at the disc
        return self._obs(), {}

    def _obs(self):
        return np.asarray(dubins.render(jnp.asarray(self.s)[None], size=SIZE)[0])

    def step(self, a):
        assert isinstance(a, int)
        self.s = np.asarray(dubins.step_discrete(jnp.asarray(self.s), jnp.asarray(a)))
        fail = bool(np.hypot(self.s[0], self.s[1]) < 0.5)
        return self._obs(), 0.0, fail, False, {"failure": fail}


def test_gym_wrapper_matches_the_filter(dubins_parts):
    flt = make_filter(dubins_parts)
    env = GymSafetyFilter(NumpyDubins(), flt, obs_fn=lambda o: {"image": o})
    obs, _ = env.reset(seed=0)
    ref_state = flt.init(1)
    for t in range(5):
        a_ref, ref_state, d = flt(ref_state, {"image": obs[None]}, np.array([1], np.int32))
        obs, _, terminated, truncated, info = env.step(1)
        assert info["filter_allowed"] == bool(d["allowed"][0]) and info["filter_halted"] == bool(d["halted"][0])
        assert info["filter_q_task"] == pytest.approx(float(d["q_task"][0]), rel=1e-5, abs=1e-6)
        assert isinstance(info["filter_action"], int)
        if info["filter_allowed"]:
            assert info["filter_action"] == 1                          # the task action unchanged
        if terminated or truncated:
            break


def test_gym_halt_truncates(dubins_parts):
    env = GymSafetyFilter(NumpyDubins(), make_filter(dubins_parts, epsilon=-1e30), obs_fn=lambda o: {"image": o})
    env.reset(seed=0)
    _, _, terminated, truncated, info = env.step(0)
    assert truncated and not terminated and info["filter_halted"]   # HALT: truncation (the MDP did not end)
    assert info["cost"] == 1.0


def test_gym_wrapper_needs_reset_and_a_dict(dubins_parts):
    env = GymSafetyFilter(NumpyDubins(), make_filter(dubins_parts))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset()
    with pytest.raises(ValueError, match="obs_fn must return a dict"):
        env.step(0)
