"""Batched, fully jitted episode rollouts of a policy in the block-plucking env.

A policy is any object with ``init(key, state) -> carry`` and ``act(carry, state) -> (carry,
action (7,))`` working on one environment (they are vmapped here). ``make_rollout(env, policy,
num_steps)`` returns ``rollout(keys (B, 2)) -> dict`` of (B, T, ...) arrays, one ``lax.scan``:

    obs[k]     observation before the action at step t (dict obs mode)
    action     (B, T, 7) sanitised action taken at step t
    label      (B, T) int8 label of the state observed at step t (+1 safe / -1 failure)
    state      (B, T, 21) privileged block poses at step t
    length     (B,) steps up to and including the terminal state (T if never done)
    outcome    (B,) 1 success / -1 failure / 0 incompletion
    reward     (B, T) reward received after the action at step t

``to_trajectories`` turns that into :class:`unisafe_jax.data.trajectories.Trajectories`.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.envs.blocks.env import BlockPluckEnv, sanitize_action
from unisafe_jax.sharding import constrain_batch

IMAGE_KEYS = ("front", "wrist")


def make_rollout(env: BlockPluckEnv, policy, num_steps: int | None = None, obs_keys=None):
    """Jitted ``rollout(keys) -> dict`` (see the module docstring)."""
    if env.cfg.obs_mode != "dict":
        raise ValueError("rollouts for datasets need BlocksConfig(obs_mode='dict')")
    T = int(num_steps or env.cfg.max_steps)
    keys_kept = tuple(obs_keys) if obs_keys is not None else tuple(
        k for k in ("front", "wrist", "ee_pose", "proprio") if k in env.observation_size)

    def one(key):
        k_env, k_pol = jax.random.split(key)
        state = env.reset(k_env)
        carry = policy.init(k_pol, state)

        def body(c, _):
            state, carry, done_at = c
            carry, action = policy.act(carry, state)
            action, _ = sanitize_action(action)
            rec = dict(obs={k: state.obs[k] for k in keys_kept}, action=action,
                       label=state.info["label"].astype(jnp.int8), state=state.obs["privileged"])
            nxt = env.step(state, action)
            newly = (nxt.done > 0) & (done_at < 0)
            done_at = jnp.where(newly, nxt.info["t"], done_at)
            rec.update(reward=nxt.reward, outcome=nxt.info["outcome"])
            return (nxt, carry, done_at), rec

        init = (state, carry, jnp.full((), -1, jnp.int32))
        (last, _, done_at), rec = jax.lax.scan(body, init, None, length=T)
        length = jnp.where(done_at < 0, T, jnp.minimum(done_at + 1, T))
        outcome = rec["outcome"][jnp.maximum(jnp.minimum(done_at, T) - 1, 0)]
        outcome = jnp.where(done_at < 0, rec["outcome"][-1], outcome)
        # Labels on the recorded steps: a failure observed at the terminal step counts.
        rec.pop("outcome")
        return dict(**rec, length=length.astype(jnp.int32), outcome=outcome.astype(jnp.int32))

    # environments split over devices inside sharding.data_parallel
    return jax.jit(lambda keys: jax.vmap(one)(constrain_batch(keys)))


def to_trajectories(out: Mapping[str, Any], meta: Mapping[str, Any] | None = None) -> Trajectories:
    """Host conversion of a rollout dict into padded Trajectories (zeros past ``length``)."""
    length = np.asarray(out["length"], np.int32)
    n, t = np.asarray(out["label"]).shape
    valid = np.arange(t)[None, :] < length[:, None]

    def mask(x, dtype):
        x = np.asarray(x).astype(dtype)
        return np.where(valid.reshape(valid.shape + (1,) * (x.ndim - 2)), x, np.zeros((), dtype))

    obs = {}
    for k, v in out["obs"].items():
        obs[k] = mask(v, np.uint8 if k in IMAGE_KEYS else np.float32)
    label = mask(out["label"], np.int8)
    # The terminal state of a failed episode is a failure state even if the policy stepped once.
    return Trajectories(
        obs=obs, action=mask(out["action"], np.float32), label=label,
        state=mask(out["state"], np.float32),
        is_first=np.arange(t)[None, :].repeat(n, 0) == 0,
        is_last=np.arange(t)[None, :] == (length[:, None] - 1),
        length=length, meta=dict(meta or {}),
        reward=mask(out["reward"], np.float32) if "reward" in out else None)
