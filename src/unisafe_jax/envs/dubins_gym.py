"""The Dubins car as a gymnasium environment (image observations), registered as ``unisafe_jax/Dubins-v0``.

    import gymnasium as gym
    import unisafe_jax.envs.dubins_gym   # noqa: F401  (registers the id)
    env = gym.make("unisafe_jax/Dubins-v0", image_size=16, failure="obstacle")
    envs = gym.make_vec("unisafe_jax/Dubins-v0", num_envs=8, vectorization_mode="sync", image_size=16)

The same car, starts, rendering and ``info`` as the brax :class:`~unisafe_jax.envs.dubins_brax.DubinsEnv`
(one jitted brax step per ``step``): observations uint8 ``(image_size, image_size, 3)``; actions
``Discrete(3)`` (the turn rates of :data:`~unisafe_jax.envs.dubins.DISCRETE_ACTIONS`); reward the
progress toward ``goal``; ``terminated`` at a failure or on leaving the box; ``truncated`` after
``max_episode_steps`` (100, gymnasium's ``TimeLimit``); ``info``: ``margin``, ``failure``, ``cost``
(= failure: safety-gymnasium's convention), ``out_of_box``, ``state`` (x, y, theta). Keyword arguments
are :class:`~unisafe_jax.envs.dubins_brax.DubinsEnvConfig` fields.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_ID = "unisafe_jax/Dubins-v0"


class DubinsGymEnv(gym.Env):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, render_mode: str | None = None, **config):
        import jax

        from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig

        self.config = DubinsEnvConfig(**config)
        self._env = DubinsEnv(self.config)
        n = self.config.image_size
        self.observation_space = gym.spaces.Box(0, 255, (n, n, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(self._env.action_size)
        self.render_mode = render_mode
        self._reset = jax.jit(self._env.reset)
        self._step = jax.jit(self._env.step)
        self._state = None

    def _out(self, state):
        info = {k: float(state.info[k]) for k in ("margin", "failure", "cost", "out_of_box")}
        info["state"] = np.asarray(state.pipeline_state)
        return np.asarray(state.obs["image"]), info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import jax

        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._state = self._reset(key)
        return self._out(self._state)

    def step(self, action):
        if self._state is None:
            raise RuntimeError("DubinsGymEnv: call reset() before step()")
        a = int(action)
        if not self.action_space.contains(a):
            raise ValueError(f"DubinsGymEnv: action {action!r} is not in {self.action_space}")
        self._state = self._step(self._state, np.eye(self._env.action_size, dtype=np.float32)[a])
        obs, info = self._out(self._state)
        return obs, float(self._state.reward), bool(info["failure"] or info["out_of_box"]), False, info

    def render(self):
        return None if self._state is None else np.asarray(self._state.obs["image"])


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="unisafe_jax.envs.dubins_gym:DubinsGymEnv", max_episode_steps=100)

__all__ = ["DubinsGymEnv", "ENV_ID"]
