"""``GymSafetyFilter``: a safety filter around a host-side gymnasium environment (numpy in and out).

    env = GymSafetyFilter(gymnasium.make(...), load_filter("runs/obstacle/filter_unisafe"),
                          obs_fn=lambda obs: {"image": obs})
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(policy(obs))   # info["filter_*"]

For policies and environments that are not JAX: one environment, the filter's jitted decision
called with batch 1 per step (compiled once). Actions: a ``Discrete`` action space hands integers
both ways; a ``Box`` space of a discrete filter is read as scores (argmax) and receives one-hot
vectors; continuous filters pass vectors through. A HALT of a discrete filter ends the episode
(reported as ``terminated``: the filter stopped the operation, which a learner should not
bootstrap through; the environment receives the safe action for that last step); ``info`` gains ``filter_allowed``,
``filter_intervened``, ``filter_halted``, ``filter_invalid``, ``filter_q``, ``filter_u``,
``filter_value``, ``filter_task_action``. Needs ``gymnasium`` (``pip install unisafe-jax[gym]``).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

try:
    import gymnasium as gym
except ImportError as e:   # pragma: no cover - the optional extra is missing
    raise ImportError("GymSafetyFilter needs gymnasium: pip install 'unisafe-jax[gym]'") from e

from unisafe_jax.filter import SafetyFilter
from unisafe_jax.wrappers._actions import executed_index, to_env_action, to_filter_action


class GymSafetyFilter(gym.Wrapper):
    """Filter every action of a gymnasium ``env`` (see the module docstring).

    obs_fn: ``obs -> {key: array}`` of the filter's observation spec (default: the observation if it
    is already such a dict). halt_ends_episode: default True for discrete filters, False otherwise."""

    def __init__(self, env: gym.Env, safety_filter: SafetyFilter, obs_fn: Callable[[Any], dict] | None = None,
                 halt_ends_episode: bool | None = None):
        super().__init__(env)
        self.safety_filter = safety_filter
        self.obs_fn = obs_fn if obs_fn is not None else (lambda o: o)
        self.discrete = bool(safety_filter.fns.discrete)
        self.halt_ends_episode = self.discrete if halt_ends_episode is None else bool(halt_ends_episode)
        space = env.action_space
        self._int_actions = isinstance(space, gym.spaces.Discrete)
        self._start = int(space.start) if self._int_actions else 0
        if self._int_actions and not self.discrete:
            raise ValueError("GymSafetyFilter: a Discrete action space needs a discrete (DDQN) filter")
        n = int(space.n) if self._int_actions else int(np.prod(space.shape))
        if n != safety_filter.action_dim:
            raise ValueError(f"GymSafetyFilter: the environment takes {space.shape} actions, the filter's world "
                             f"model {safety_filter.action_dim}-D")
        self._fstate = None
        self._obs = None

    def _batch_obs(self, obs) -> dict:
        o = self.obs_fn(obs)
        if not isinstance(o, dict):
            raise ValueError(f"GymSafetyFilter: obs_fn must return a dict of the filter's keys "
                             f"{sorted(self.safety_filter.obs_spec)}, got {type(o).__name__}")
        return {k: np.asarray(v)[None] for k, v in o.items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._fstate = self.safety_filter.init(1)
        self._obs = obs
        return obs, info

    def step(self, action):
        if self._fstate is None:
            raise RuntimeError("GymSafetyFilter: call reset() before step()")
        a = np.asarray(action)
        if self._int_actions:
            a = a - self._start
        a_task = np.asarray(to_filter_action(self.discrete, a))[None]
        a_exec, self._fstate, d = self.safety_filter(self._fstate, self._batch_obs(self._obs), a_task)
        d = {k: np.asarray(v)[0] for k, v in d.items()}
        halted = bool(d["halted"])
        space = self.action_space
        if self._int_actions:
            env_action = int(executed_index(np.asarray(a_exec)[0], d["safe_action"], halted)) + self._start
        else:
            vec = to_env_action(self.discrete, np.asarray(a_exec)[0], d["safe_action"], halted, self.safety_filter.action_dim)
            env_action = np.asarray(vec).reshape(space.shape).astype(space.dtype)
        obs, reward, terminated, truncated, info = self.env.step(env_action)
        self._obs = obs
        info = {**info, "filter_allowed": bool(d["allowed"]), "filter_intervened": bool(d["intervened"]),
                "filter_halted": halted, "filter_invalid": bool(d["invalid"]), "filter_q": float(d["q_task"]),
                "filter_u": float(d["u_task"]), "filter_value": float(d["value"]), "filter_task_action": action,
                "filter_action": env_action}
        return obs, reward, bool(terminated or (halted and self.halt_ends_episode)), truncated, info


__all__ = ["GymSafetyFilter"]
