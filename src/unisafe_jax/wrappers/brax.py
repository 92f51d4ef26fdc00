"""``BraxSafetyFilter``: a safety filter inside a brax environment's jitted ``step``.

    from unisafe_jax.filter import load_filter
    from unisafe_jax.wrappers import BraxSafetyFilter
    flt = load_filter("runs/obstacle/filter_unisafe")
    env = BraxSafetyFilter(DubinsEnv(DubinsEnvConfig(image_size=flt.obs_spec["image"][0][0])), flt)
    state = jax.jit(jax.vmap(env.reset))(keys)                # or brax's VmapWrapper / training wrappers
    state = jax.jit(jax.vmap(env.step))(state, task_actions)  # the filter decides, then the env steps

Per step the wrapper reads the observation of the *current* state (``obs_fn(state)``, default
``state.obs``), lets the filter decide on the task action (allow / fall back / HALT), steps the
wrapped environment with the executed action, and writes into ``state.info`` the names shared with
the gymnasium wrappers (``wrappers._actions.INFO_NAMES``): ``filter_allowed``, ``filter_intervened``,
``filter_halted``, ``filter_invalid`` (0/1), ``filter_q_task`` (Q of the task action),
``filter_u_task`` / ``filter_u_safe`` (uncertainty of the task / fallback action), ``filter_value``
(Q of the fallback), ``filter_task_action``, ``filter_action`` (what the environment received), and
``cost``: 1.0 where the filter overrode the task action (fallback or HALT), else 0.0 (the wrapped
environment's own ``info['cost']`` moves to ``env_cost``). The four 0/1 flags also go to
``state.metrics``, so brax's training and evaluation loops log them (``eval/episode_filter_halted``:
HALT steps per episode, ...). Task actions with NaN / inf scores are invalid input: HALT with
``filter_invalid`` set. The filter's recurrent state lives in
``state.info['safety_filter']`` (batch 1 per environment, so ``jax.vmap`` batches it). The filter
restarts (fresh posterior, HALT cleared; ``filter_new_episode`` = 1) on the first step after an
episode boundary: this wrapper's own last ``done`` (``filter_done``, HALT included), brax
``EpisodeWrapper``'s ``episode_done`` (truncation included) or a ``done`` still set on the state.
brax's ``AutoResetWrapper`` zeroes ``done`` before stepping the inner environment, so the flags in
``info`` are what carry the boundary. A saved filter is checked against the task of the environment
(``task=``, or found for the Dubins envs): an obstacle filter around a bands environment is refused.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper

from unisafe_jax.filter import SafetyFilter, check_obs, decide, reset_filter_state
from unisafe_jax.wrappers._actions import FLAGS, VALUES, check_env_task, one_hot_action, to_env_action, to_filter_action

INFO_KEY = "safety_filter"


class BraxSafetyFilter(Wrapper):
    """Filter every action of ``env`` with ``safety_filter`` (see the module docstring).

    obs_fn: ``state -> {key: array}`` of one environment (default ``state.obs``), matching the
      filter's observation spec (keys, shapes, dtypes). halt_ends_episode: a HALT sets ``done``
      (default: True for discrete filters, whose HALT has no action; False for continuous ones,
      whose HALT holds / zeroes the command and keeps the episode running, latched). task:
      ``{"env", "failure"}`` this environment poses, checked against a saved filter's manifest (default:
      found for the Dubins env, else not checked)."""

    def __init__(self, env: Env, safety_filter: SafetyFilter, obs_fn: Callable[[State], dict] | None = None,
                 halt_ends_episode: bool | None = None, task: dict | None = None):
        super().__init__(env)
        check_env_task(safety_filter, env, task, "BraxSafetyFilter")
        self.safety_filter = safety_filter
        self.obs_fn = obs_fn if obs_fn is not None else (lambda s: s.obs)
        self.discrete = bool(safety_filter.fns.discrete)
        self.halt_ends_episode = self.discrete if halt_ends_episode is None else bool(halt_ends_episode)
        if env.action_size != safety_filter.action_dim:
            raise ValueError(f"BraxSafetyFilter: the environment takes {env.action_size}-D actions, the filter's "
                             f"world model {safety_filter.action_dim}-D")

    @property
    def _env_has_cost(self) -> bool:
        """Whether the wrapped environment writes its own ``info['cost']`` (traced once, shapes only)."""
        has = self.__dict__.get("_has_cost")
        if has is None:
            has = "cost" in jax.eval_shape(self.env.reset, jax.random.PRNGKey(0)).info
            self.__dict__["_has_cost"] = has
        return has

    def _check_obs(self, obs) -> dict:
        """One environment's observation, checked against the filter's spec -> a batch of 1."""
        check_obs(self.safety_filter.obs_spec, obs, (), "BraxSafetyFilter (obs_fn of one environment)")
        return {k: v[None] for k, v in obs.items()}

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        self._check_obs(self.obs_fn(state))
        zero = jnp.zeros(())
        info = dict(state.info)
        if "cost" in info:
            info["env_cost"] = info.pop("cost")
        info.update({INFO_KEY: self.safety_filter.init(1), **{f"filter_{k}": zero for k in FLAGS + VALUES},
                     "filter_done": zero, "filter_new_episode": zero, "cost": zero,
                     "filter_task_action": jnp.zeros((self.env.action_size,)),
                     "filter_action": jnp.zeros((self.env.action_size,))})
        metrics = {**state.metrics, **{f"filter_{k}": zero for k in FLAGS}}
        return state.replace(info=info, metrics=metrics)

    def step(self, state: State, action: jax.Array) -> State:
        flt = self.safety_filter
        fstate = state.info[INFO_KEY]
        fresh = flt.init(1)
        zero = jnp.zeros(())
        boundary = ((state.info.get("filter_done", zero) > 0) | (state.info.get("episode_done", zero) > 0)
                    | (state.done > 0))
        fstate = reset_filter_state(fstate, jnp.reshape(boundary, (1,)), fresh.latent)
        first = fstate.is_first[0]          # a fresh posterior: the first decision of an episode
        obs = self._check_obs(self.obs_fn(state))
        a_task = to_filter_action(self.discrete, action)[None]
        a_exec, fstate, d = decide(flt.fns, flt.config, flt.params, fstate, obs, a_task)
        halted = d["halted"][0]
        env_action = to_env_action(self.discrete, a_exec[0], d["safe_action"][0], halted, self.env.action_size)
        nxt = self.env.step(state, env_action)
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        done = (jnp.maximum(nxt.done, halted.astype(nxt.done.dtype)) if self.halt_ends_episode
                else nxt.done)
        flags = {f"filter_{k}": f32(d[k][0]) for k in FLAGS}
        info = dict(nxt.info)
        if self._env_has_cost:
            info["env_cost"] = info.pop("cost")
        info.update({INFO_KEY: fstate, **flags, **{f"filter_{k}": f32(d[k][0]) for k in VALUES},
                     "filter_done": f32(done), "filter_new_episode": f32(first),
                     "filter_task_action": one_hot_action(self.discrete, a_task[0], self.env.action_size),
                     "filter_action": f32(env_action), "cost": f32(d["intervened"][0] | halted)})
        return nxt.replace(done=done, info=info, metrics={**nxt.metrics, **flags})


__all__ = ["BraxSafetyFilter", "INFO_KEY"]
