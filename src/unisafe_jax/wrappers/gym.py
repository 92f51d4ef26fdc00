"""Safety filters around host-side gymnasium environments (numpy in and out).

    import gymnasium as gym
    import unisafe_jax.envs.dubins_gym                       # registers "unisafe_jax/Dubins-v0"
    flt = load_filter("runs/obstacle/filter_unisafe")
    size = flt.obs_spec["image"][0][0]
    env = GymSafetyFilter(gym.make("unisafe_jax/Dubins-v0", image_size=size), flt,
                          obs_fn=lambda obs: {"image": obs})
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(policy(obs))   # info["filter_*"], info["cost"]

    envs = GymVectorSafetyFilter(gym.vector.SyncVectorEnv([lambda: gym.make(...)] * 8), flt,
                                 obs_fn=lambda obs: {"image": obs})  # one batched filter call per step

:class:`GymSafetyFilter` wraps one environment (the filter's jitted decision with batch 1 per step,
compiled once); :class:`GymVectorSafetyFilter` a gymnasium vector environment (``SyncVectorEnv`` /
``AsyncVectorEnv``, autoreset mode ``NEXT_STEP``, gymnasium's default) with **one** call of the
batched filter per step for all sub-environments. Actions: a ``Discrete`` action space hands
integers both ways; a ``Box`` space of a discrete filter is read as scores (argmax) and receives
one-hot vectors; continuous filters pass vectors through. Scores or vectors that are not finite
(NaN) are invalid input: HALT with ``filter_invalid`` set, as for a bad observation.

**HALT** (``halt_ends_episode``, default True for discrete filters) ends the episode as a
**truncation** (``truncated=True``, ``terminated`` as the environment says): the filter stopped the
operation, the MDP did not end, so a learner may bootstrap through it. The environment receives the
safe action for that last step. In the vector wrapper the halted sub-environment is reset at the next
step (its observation then is the reset one and its reward 0, as gymnasium's ``NEXT_STEP`` autoreset
does; the sub-environment is stepped once more and reset behind the scenes).

``info`` (single env: scalars; vector env: arrays of ``num_envs``) gains the names shared with the
brax wrapper (``wrappers._actions.INFO_NAMES``): ``filter_allowed``, ``filter_intervened``,
``filter_halted``, ``filter_invalid``, ``filter_q_task``, ``filter_u_task``, ``filter_u_safe``,
``filter_value``, ``filter_task_action``, ``filter_action``, and ``cost`` (1.0 where the filter
overrode the task action, fallback or HALT, else 0.0; the environment's own ``cost`` moves to
``env_cost``). ``reset`` returns the same keys (no decision yet: flags False, figures 0, cost 0).
A saved filter is checked against the environment's task (``task=``, or found for the Dubins env).
Needs ``gymnasium`` (``pip install unisafe-jax[gym]``).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

try:
    import gymnasium as gym
except ImportError as e:   # pragma: no cover - the optional extra is missing
    raise ImportError("GymSafetyFilter needs gymnasium: pip install 'unisafe-jax[gym]'") from e

from unisafe_jax.filter import HALT_ACTION, SafetyFilter, check_obs, decide, reset_filter_state
from unisafe_jax.wrappers._actions import FLAGS, VALUES, check_env_task


class _Core:
    """Host-side action / observation plumbing shared by the single and vector wrappers."""

    def _setup(self, safety_filter: SafetyFilter, space, obs_fn, halt_ends_episode, who: str):
        import functools

        import jax

        self.safety_filter = safety_filter
        self.obs_fn = obs_fn if obs_fn is not None else (lambda o: o)
        self.discrete = bool(safety_filter.fns.discrete)
        self.halt_ends_episode = self.discrete if halt_ends_episode is None else bool(halt_ends_episode)
        self._who = who
        self._int_actions = isinstance(space, gym.spaces.Discrete)
        self._start = int(space.start) if self._int_actions else 0
        self._space = space
        if self._int_actions and not self.discrete:
            raise ValueError(f"{who}: a Discrete action space needs a discrete (DDQN) filter")
        n = int(space.n) if self._int_actions else int(np.prod(space.shape))
        if n != safety_filter.action_dim:
            raise ValueError(f"{who}: the environment takes {space.shape or space.n} actions, the filter's world "
                             f"model {safety_filter.action_dim}-D")
        flt = safety_filter
        self._decide = jax.jit(functools.partial(decide, flt.fns, flt.config))
        self._reset_rows = jax.jit(lambda s, done: reset_filter_state(s, done, flt.init(s.is_first.shape[0]).latent))

    def _batch_obs(self, obs, b: int) -> dict:
        o = self.obs_fn(obs)
        if not isinstance(o, dict):
            raise ValueError(f"{self._who}: obs_fn must return a dict of the filter's keys "
                             f"{sorted(self.safety_filter.obs_spec)}, got {type(o).__name__}")
        o = {k: np.asarray(v) for k, v in o.items()}
        if b == 0:      # one environment
            o = {k: v[None] for k, v in o.items()}
        check_obs(self.safety_filter.obs_spec, o, (max(b, 1),), self._who)
        return o

    def _task_actions(self, action, b: int) -> np.ndarray:
        """Environment actions (B, ...) -> filter actions: int32 (B,) (HALT_ACTION for non-finite scores)
        or float32 (B, A)."""
        a = np.asarray(action)
        if self._int_actions:
            a = a.reshape(b).astype(np.int64) - self._start
            bad = (a < 0) | (a >= self.safety_filter.action_dim)
            if bad.any():
                raise ValueError(f"{self._who}: actions {(a + self._start)[bad][:5].tolist()} are outside the "
                                 f"action space {self._space}")
            return a.astype(np.int32)
        a = a.reshape(b, -1).astype(np.float32)
        if self.discrete:
            ok = np.isfinite(a).all(-1)
            return np.where(ok, np.argmax(np.where(np.isfinite(a), a, -np.inf), -1), HALT_ACTION).astype(np.int32)
        return a

    def _env_actions(self, a_exec, d) -> np.ndarray:
        """The filter's executed actions (B,) / (B, A) -> what the environment gets (B, ...)."""
        a_exec, safe, halted = np.asarray(a_exec), np.asarray(d["safe_action"]), np.asarray(d["halted"])
        if self.discrete:
            idx = np.where(halted, safe, a_exec).astype(np.int64)    # HALT: the safe action for the last step
            if self._int_actions:
                return idx + self._start
            vec = np.eye(self.safety_filter.action_dim, dtype=np.float32)[idx]
            return vec.reshape((-1,) + self._space.shape).astype(self._space.dtype)
        return a_exec.reshape((-1,) + self._space.shape).astype(self._space.dtype)

    def _info(self, d, task_action, env_action, info: dict, b: int) -> dict:
        info = dict(info)
        if "cost" in info:
            info["env_cost"] = info.pop("cost")
        one = (lambda x, f: f(np.asarray(x)[0])) if b == 0 else (lambda x, f: np.asarray(x).astype(
            bool if f is bool else np.float64))
        for k in FLAGS:
            info[f"filter_{k}"] = one(d[k], bool)
        for k in VALUES:
            info[f"filter_{k}"] = one(d[k], float)
        over = np.asarray(d["intervened"]) | np.asarray(d["halted"])
        info["cost"] = float(over[0]) if b == 0 else over.astype(np.float64)
        info["filter_task_action"] = task_action
        info["filter_action"] = (int(env_action[0]) if self._int_actions else env_action[0]) if b == 0 else env_action
        return info

    def _reset_info(self, info: dict, b: int) -> dict:
        info = dict(info)
        if "cost" in info:
            info["env_cost"] = info.pop("cost")
        if b == 0:
            info.update({f"filter_{k}": False for k in FLAGS})
            info.update({f"filter_{k}": 0.0 for k in VALUES})
            info["cost"] = 0.0
        else:
            info.update({f"filter_{k}": np.zeros(b, bool) for k in FLAGS})
            info.update({f"filter_{k}": np.zeros(b) for k in VALUES})
            info["cost"] = np.zeros(b)
        return info


class GymSafetyFilter(_Core, gym.Wrapper):
    """Filter every action of a gymnasium ``env`` (see the module docstring).

    obs_fn: ``obs -> {key: array}`` of the filter's observation spec (default: the observation if it
    is already such a dict). halt_ends_episode: default True for discrete filters, False otherwise.
    task: ``{"env", "failure"}`` checked against a saved filter's manifest (default: found for the
    Dubins env)."""

    def __init__(self, env: gym.Env, safety_filter: SafetyFilter, obs_fn: Callable[[Any], dict] | None = None,
                 halt_ends_episode: bool | None = None, task: dict | None = None):
        gym.Wrapper.__init__(self, env)
        check_env_task(safety_filter, env, task, "GymSafetyFilter")
        self._setup(safety_filter, env.action_space, obs_fn, halt_ends_episode, "GymSafetyFilter")
        self._fstate = None
        self._obs = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._fstate = self.safety_filter.init(1)
        self._obs = obs
        return obs, self._reset_info(info, 0)

    def step(self, action):
        if self._fstate is None:
            raise RuntimeError("GymSafetyFilter: call reset() before step()")
        a_task = self._task_actions(action, 1)
        a_exec, self._fstate, d = self._decide(self.safety_filter.params, self._fstate,
                                               self._batch_obs(self._obs, 0), a_task)
        d = {k: np.asarray(v) for k, v in d.items()}
        env_action = self._env_actions(a_exec, d)
        halted = bool(d["halted"][0])
        obs, reward, terminated, truncated, info = self.env.step(
            int(env_action[0]) if self._int_actions else env_action[0])
        self._obs = obs
        info = self._info(d, action, env_action, info, 0)
        return obs, reward, bool(terminated), bool(truncated or (halted and self.halt_ends_episode)), info


class GymVectorSafetyFilter(_Core, gym.vector.VectorWrapper):
    """Filter a gymnasium vector environment with one batched filter call per step (see the module
    docstring). Arguments as :class:`GymSafetyFilter`; ``obs_fn`` maps the *batched* observation."""

    def __init__(self, env: gym.vector.VectorEnv, safety_filter: SafetyFilter,
                 obs_fn: Callable[[Any], dict] | None = None, halt_ends_episode: bool | None = None,
                 task: dict | None = None):
        gym.vector.VectorWrapper.__init__(self, env)
        mode = env.metadata.get("autoreset_mode", None)
        if mode is not None and getattr(mode, "name", str(mode)) not in ("NEXT_STEP", "next_step"):
            raise ValueError(f"GymVectorSafetyFilter: needs autoreset_mode NEXT_STEP (gymnasium's default), got {mode}")
        sub = getattr(env, "envs", [None])[0]
        check_env_task(safety_filter, sub, task, "GymVectorSafetyFilter")
        self._setup(safety_filter, env.single_action_space, obs_fn, halt_ends_episode, "GymVectorSafetyFilter")
        self.n = int(env.num_envs)
        self._fstate = None
        self._obs = None
        self._ended = np.zeros(self.n, bool)     # the env auto-resets these at the next step
        self._halted = np.zeros(self.n, bool)    # halted by the filter: reset by this wrapper at the next step

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._fstate = self.safety_filter.init(self.n)
        self._obs = obs
        self._ended[:] = False
        self._halted[:] = False
        return obs, self._reset_info(info, self.n)

    def step(self, actions):
        if self._fstate is None:
            raise RuntimeError("GymVectorSafetyFilter: call reset() before step()")
        a_task = self._task_actions(actions, self.n)
        a_exec, self._fstate, d = self._decide(self.safety_filter.params, self._fstate,
                                               self._batch_obs(self._obs, self.n), a_task)
        d = {k: np.asarray(v) for k, v in d.items()}
        env_actions = self._env_actions(a_exec, d)
        obs, reward, terminated, truncated, info = self.env.step(env_actions)
        reward, terminated, truncated = np.array(reward), np.array(terminated), np.array(truncated)
        restarted = self._ended | self._halted         # rows that start a new episode at this step
        if self._halted.any():                         # the filter ended them: reset now (NEXT_STEP semantics)
            obs_new, _ = self.env.reset(options={"reset_mask": self._halted.copy()})
            obs = np.where(self._halted.reshape((-1,) + (1,) * (np.ndim(obs) - 1)), obs_new, obs)
            reward[self._halted] = 0.0
            terminated[self._halted] = False
            truncated[self._halted] = False
        if restarted.any():                            # their decision was on the old episode: drop it
            self._fstate = self._reset_rows(self._fstate, restarted)
            for k in FLAGS:
                d[k] = np.where(restarted, False, d[k])
        halted = d["halted"] & self.halt_ends_episode & ~terminated & ~truncated
        truncated = truncated | halted
        self._ended = terminated | truncated & ~halted
        self._halted = halted
        self._obs = obs
        info = self._info(d, actions, env_actions, info, self.n)
        info["filter_new_episode"] = restarted
        return obs, reward, terminated, truncated, info


__all__ = ["GymSafetyFilter", "GymVectorSafetyFilter"]
