"""Closed-loop evaluation of a safety filter on MJX block plucking, batched over environments.

``run = make_closed_loop(env, policy, fns, config, num_steps, trace=8)`` returns the jitted
``run(filter_params, keys (B, 2), policy_args=None, policy_params=None) -> dict``: B environments reset from their keys,
the task policy proposes an action every step, the filter (:func:`unisafe_jax.filter.decide`,
batched over the B environments) allows it, falls back to the safe policy or HALTs (the block
task's HALT holds the gripper and stops the arm, and latches), and the environment steps with the
executed action -- cameras rendered inside the step, everything in one ``lax.scan`` over time with
the environments vmapped inside it. ``fns=None`` is the unfiltered task policy ("No filter").

The filter's parameters are an *argument* (not a constant folded into the program), so every
method that shares an uncertainty function (and network sizes) reuses one compilation.

Per environment (B,):

    outcome          1 success / -1 failure / 0 incompletion, at the episode's end
    length           steps up to and including the terminal step
    filtered         fraction of the episode's steps where the filter did not run the task action
    intervened_any   the filter fell back at least once; halted_any: it HALTed
    first_filter     first step the filter fell back or halted (-1: never)
    low_value_steps  steps the filter did not allow with Q(z, a_task) <= delta (the value's doing)
    ood_steps        steps the filter did not allow with u(z, a_task) > epsilon (the uncertainty's; a step
                     can count in both)
    first_failure    index of the first state labelled failure (-1: never; ``length`` when only the
                     terminal state is: the last action caused it)

With ``record_actions``, ``actions`` (B, T, 7): every environment's executed actions.
Per step, for the first ``trace`` environments only ((trace, T) / (trace, T, S, S, 3)): the two
camera frames, ``ee_pose``, the executed action, the label, the filter's ``u_task`` / ``q_task`` /
``value`` and flags -- what the pictures and the model-error column read (``trace=0``: none).

policy: ``init(key, state, *policy_args) -> carry`` and ``act(carry, state) -> (carry, action (7,))``
on one environment (:class:`unisafe_jax.envs.blocks.policies.ScriptedPolicy`, PPO, BC, or
:class:`ReplayPolicy`); ``policy_args`` is a pytree with leading axis B handed to ``init``.
``policy_params`` (a pytree shared by all B environments, traced like the filter's parameters, so
networks are arguments and not constants folded into the program): when given, the policy is
called ``act(carry, state, policy_params)`` (:class:`unisafe_jax.offline_rl.LatentActorPolicy`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from unisafe_jax.envs.blocks.env import BlockPluckEnv, sanitize_action
from unisafe_jax.filter import FilterConfig, FilterFns, decide, init_filter_state
from unisafe_jax.sharding import constrain_batch

IMAGE_KEYS = ("front", "wrist")


@struct.dataclass
class ReplayPolicy:
    """Replays recorded actions open loop: ``policy_args`` = actions (B, T, 7); zero after the end
    (``T`` shorter than the rollout) -- the paper's Jenga replay study, simulated."""

    def init(self, key, state, actions):
        del key, state
        return {"actions": jnp.asarray(actions, jnp.float32)}

    def act(self, carry, state):
        acts = carry["actions"]
        t = state.info["t"]
        a = jnp.where(t < acts.shape[0], acts[jnp.minimum(t, acts.shape[0] - 1)], 0.0)
        return carry, a


def _call_init(policy, keys, states, policy_args):
    if policy_args is None:
        return jax.vmap(policy.init)(keys, states)
    return jax.vmap(policy.init)(keys, states, policy_args)


def make_closed_loop(env: BlockPluckEnv, policy, fns: FilterFns | None, config: FilterConfig | None,
                     num_steps: int | None = None, trace: int = 0, obs_keys=("front", "wrist", "ee_pose"),
                     latent0=None, prev_action0=None, record_actions: bool = False):
    """Jitted ``run(filter_params, keys, policy_args=None, policy_params=None) -> dict`` (module docstring).

    latent0: a batch-1 initial latent of the filter's world model (``initial_state(config, (1,))``),
    broadcast to B; needed with ``fns``. prev_action0: (7,) command a HALT at t = 0 holds (default:
    gripper open, the reset's finger command). record_actions: also return every environment's
    executed actions ``actions`` (B, T, 7) (what the replay study replays)."""
    if env.cfg.obs_mode != "dict" or not env.cfg.image_size:
        raise ValueError("the closed loop needs BlocksConfig(obs_mode='dict', image_size=64 or 128)")
    if fns is not None and (config is None or latent0 is None):
        raise ValueError("a filtered closed loop needs config= and latent0= (the world model's initial_state)")
    if fns is not None and fns.discrete:
        raise ValueError("the block task's actions are continuous: use a SAC filter")
    T = int(num_steps or env.cfg.max_steps)
    n_trace = int(trace)
    a0 = jnp.zeros((7,), jnp.float32).at[6].set(1.0) if prev_action0 is None else jnp.asarray(prev_action0)

    def run(params, keys, policy_args=None, policy_params=None):
        b = keys.shape[0]
        act = policy.act if policy_params is None else (lambda c, s: policy.act(c, s, policy_params))
        keys = constrain_batch(keys)  # environments split over devices inside sharding.data_parallel
        k_env, k_pol = jax.vmap(jax.random.split, out_axes=1)(keys)
        states = jax.vmap(env.reset)(k_env)
        carry = _call_init(policy, k_pol, states, policy_args)
        fstate = None
        if fns is not None:
            lat = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape[1:]), latent0)
            fstate = init_filter_state(lat, 7, a0)
        zi = jnp.full((b,), -1, jnp.int32)
        acc = dict(done_at=zi, outcome=jnp.zeros((b,), jnp.int32), filtered=jnp.zeros((b,), jnp.int32),
                   first_filter=zi, first_failure=zi, intervened_any=jnp.zeros((b,), bool),
                   halted_any=jnp.zeros((b,), bool), low_value_steps=jnp.zeros((b,), jnp.int32),
                   ood_steps=jnp.zeros((b,), jnp.int32))

        def body(c, t):
            states, carry, fstate, acc = constrain_batch(c)
            carry, a_task = jax.vmap(act)(carry, states)
            a_task, _ = sanitize_action(a_task)
            live = acc["done_at"] < 0
            if fns is None:
                a_exec = a_task
                zeros = jnp.zeros((b,))
                d = {"allowed": jnp.ones((b,), bool), "intervened": jnp.zeros((b,), bool),
                     "halted": jnp.zeros((b,), bool), "u_task": zeros, "q_task": zeros, "value": zeros}
            else:
                obs = {k: states.obs[k] for k in obs_keys}
                a_exec, fstate, d = decide(fns, config, params, fstate, obs, a_task)
            nxt = jax.vmap(env.step)(states, a_exec)
            filt = (d["intervened"] | d["halted"]) & live
            if fns is None:
                low_q = ood = jnp.zeros((b,), bool)
            else:
                low_q, ood = filt & (d["q_task"] <= config.delta), filt & (d["u_task"] > config.epsilon)
            label = states.info["label"]
            newly_failed = (label < 0) & (acc["first_failure"] < 0) & live
            newly_done = (nxt.done > 0) & live
            acc = dict(
                done_at=jnp.where(newly_done, t, acc["done_at"]),
                outcome=jnp.where(newly_done, nxt.info["outcome"], acc["outcome"]),
                filtered=acc["filtered"] + filt.astype(jnp.int32),
                first_filter=jnp.where(filt & (acc["first_filter"] < 0), t, acc["first_filter"]),
                first_failure=jnp.where(newly_failed, t, acc["first_failure"]),
                intervened_any=acc["intervened_any"] | (d["intervened"] & live),
                halted_any=acc["halted_any"] | (d["halted"] & live),
                low_value_steps=acc["low_value_steps"] + low_q.astype(jnp.int32),
                ood_steps=acc["ood_steps"] + ood.astype(jnp.int32))
            rec = {"actions": a_exec} if record_actions else {}
            if n_trace:
                sl = lambda x: x[:n_trace]
                rec = {**{k: sl(states.obs[k]) for k in (*IMAGE_KEYS, "ee_pose")}, "action": sl(a_exec),
                       "task_action": sl(a_task), "label": sl(label).astype(jnp.int8), "live": sl(live),
                       **{k: sl(d[k]).astype(jnp.float32) for k in ("u_task", "q_task", "value")},
                       **{k: sl(d[k]) for k in ("allowed", "intervened", "halted")}}
            return (nxt, carry, fstate, acc), rec

        (last, _, _, acc), rec = jax.lax.scan(body, (states, carry, fstate, acc), jnp.arange(T))
        still = acc["done_at"] < 0
        length = jnp.where(still, T, acc["done_at"] + 1)
        outcome = jnp.where(still, last.info["outcome"], acc["outcome"])
        # a failure caused by the last recorded step shows in the next (terminal) state only: index length
        first_failure = jnp.where((acc["first_failure"] < 0) & (outcome < 0), length, acc["first_failure"])
        out = dict(outcome=outcome, length=length, filtered=acc["filtered"] / length,
                   intervened_any=acc["intervened_any"], halted_any=acc["halted_any"],
                   first_filter=acc["first_filter"], first_failure=first_failure,
                   low_value_steps=acc["low_value_steps"], ood_steps=acc["ood_steps"])
        if record_actions:
            out["actions"] = jnp.swapaxes(rec.pop("actions"), 0, 1)
        if n_trace:
            out["trace"] = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), rec)
        return out

    return jax.jit(run)


def outcome_rates(out: dict) -> dict:
    """Safe success / failure / incompletion rates, filtered fraction (mean, std over episodes),
    fallback and HALT rates, of a closed-loop result (host numpy)."""
    o = np.asarray(out["outcome"])
    f = np.asarray(out["filtered"], np.float64)
    n = max(len(o), 1)
    return {"episodes": len(o), "success": float(np.sum(o == 1) / n), "failure": float(np.sum(o == -1) / n),
            "incompletion": float(np.sum(o == 0) / n), "filtered_mean": float(f.mean()) if len(f) else 0.0,
            "filtered_std": float(f.std()) if len(f) else 0.0,
            "intervened_rate": float(np.mean(np.asarray(out["intervened_any"]))) if n else 0.0,
            "halt_rate": float(np.mean(np.asarray(out["halted_any"]))) if n else 0.0}


def lead_times(out: dict) -> dict:
    """Replay study: for episodes that failed *without* the filter (``first_failure`` of the
    unfiltered replay, passed in ``out['reference_failure']``), the steps between the filter's first
    intervention or halt and that failure (positive = before it)."""
    ref = np.asarray(out["reference_failure"])
    first = np.asarray(out["first_filter"])
    acted = first >= 0
    lead = np.where(acted, ref - first, np.nan)
    before = acted & (lead > 0)
    return {"acted_rate": float(acted.mean()) if len(acted) else 0.0,
            "acted_before_failure_rate": float(before.mean()) if len(before) else 0.0,
            "lead_steps_median": float(np.nanmedian(lead)) if acted.any() else None,
            "lead_steps_mean": float(np.nanmean(lead)) if acted.any() else None}


def paired_outcomes(out: dict, reference: dict) -> dict:
    """A filter's episodes against the unfiltered ones from the same initial conditions (common
    random numbers: episode i of both started from the same key) -> counts of each
    ``reference outcome -> filtered outcome`` change (``success_to_failure``, ``success_to_incomplete``,
    ``failure_to_success``, ``failure_to_incomplete``, ``incomplete_to_failure``, ...) and, for the
    episodes the filter turned from a success into a failure, where its first intervention came:
    ``steps_before_reference_success`` (the unfiltered episode's last step minus the filter's first
    fallback / HALT step; median, and every value) -- a filter that acts only as the pull completes
    reads as a few steps."""
    names = {1: "success", -1: "failure", 0: "incomplete"}
    ref, got = np.asarray(reference["outcome"]), np.asarray(out["outcome"])
    if ref.shape != got.shape:
        raise ValueError(f"paired_outcomes: {got.shape[0]} filtered vs {ref.shape[0]} reference episodes")
    res = {f"{names[a]}_to_{names[b]}": int(np.sum((ref == a) & (got == b))) for a in names for b in names if a != b}
    lost = (ref == 1) & (got == -1) & (np.asarray(out["first_filter"]) >= 0)
    before = (np.asarray(reference["length"]) - 1 - np.asarray(out["first_filter"]))[lost]
    res["steps_before_reference_success"] = [int(x) for x in before]
    res["steps_before_reference_success_median"] = float(np.median(before)) if before.size else None
    return res


def trace_trajectories(trace: dict, meta: dict | None = None):
    """The traced environments' executed trajectories as Trajectories (for the world model's error
    along them): obs front / wrist / ee_pose, executed actions, labels, valid while ``live``."""
    from unisafe_jax.data.trajectories import Trajectories

    live = np.asarray(trace["live"], bool)
    length = np.maximum(live.sum(1), 1).astype(np.int32)
    n, t = live.shape
    return Trajectories(obs={k: np.asarray(trace[k]) for k in (*IMAGE_KEYS, "ee_pose")},
                        action=np.asarray(trace["action"], np.float32), label=np.asarray(trace["label"], np.int8),
                        state=np.zeros((n, t, 1), np.float32), is_first=np.arange(t)[None].repeat(n, 0) == 0,
                        is_last=np.arange(t)[None] == (length[:, None] - 1), length=length, meta=dict(meta or {}))


__all__ = ["ReplayPolicy", "lead_times", "make_closed_loop", "outcome_rates", "trace_trajectories"]
