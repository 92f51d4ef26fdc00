"""Can a block pull still be saved once its fate shows? Privileged recovery of the scripted pulls (issue 30).

The scripted task policy (:mod:`unisafe_jax.envs.blocks.policies`) starts pulling the middle block at
``ScriptedRanges.t_pull`` at a per-episode speed; slow pulls drag the top block off (failure), fast
ones leave it behind. Nothing in the state predicts the speed before the pull starts, so a safety
filter can first know a pull is doomed one step into it. Whether it can then still prevent the
failure is a property of the physics, not of any learnt model; this module measures it in the true
simulator: each episode is played once by the scripted policy alone (``"continue"``) and once per
(switch step ``t_s``, intervention), where from ``t_s`` on the action is replaced by

    fast   finish the pull at the fastest speed the fallback's action bound allows
    hold   stop the grip where its waypoint is and hold it there
    back   push the middle block back along the pull direction, at the pull's own speed, to the grasp point

Each intervention acts on the six end-effector dimensions, each clipped to ``bound`` (the block
fallback's bound, :class:`unisafe_jax.reachability.api.ReachabilityConfig` ``max_action``: the
authors' 0.5), and keeps the task policy's gripper command -- exactly the actions a fallback of the
filter (:mod:`unisafe_jax.filter`) could take. Same environment key, same episode: the interventions
differ from the plain episode only from ``t_s`` on.

    out = recovery_outcomes(env, keys, switch_steps=(56, 60), modes=("fast", "hold"))
    out["outcome"]       (S, M, B) int: 1 success, -1 failure, 0 incompletion, per switch step and mode
    out["baseline"]      (B,) the plain scripted episode's outcome
    out["fail_step"]     (B,) the plain episode's first failed step (-1: it never fails)
    out["pull_speed"]    (B,) the episode's pull speed [m/s]

:func:`summarise` turns that into the share of the baseline's doomed and successful episodes that
each intervention leaves failed / successful / incomplete. :func:`saved_by_lead` asks the filter's
question instead: an intervention that starts ``k`` steps before a doomed pull's own failure -- a
filter's catch lead -- saves which share of them?
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.envs.blocks import ik
from unisafe_jax.envs.blocks import policies as P
from unisafe_jax.envs.blocks.env import BlockPluckEnv, sanitize_action

MODES = ("fast", "hold", "back")


def switched_action(params, carry, proprio, t, dt: float, ranges: P.ScriptedRanges, mode, t_switch,
                    bound: float, pos_scale: float, rot_scale: float):
    """The scripted action (7,) before ``t_switch``, the intervention ``mode`` (int index into
    :data:`MODES`, traced) from it on. The intervention's first six dimensions are clipped to
    ``[-bound, bound]``; its gripper command is the scripted one."""
    r = ranges
    a_task = P.act(params, carry, proprio, t, dt, r, pos_scale=pos_scale, rot_scale=rot_scale)
    grasp, ee = carry["grasp"], proprio[:3]
    yaw, pitch = params["yaw"], params["pitch"]
    direction = jnp.array([-jnp.cos(pitch) * jnp.cos(yaw), jnp.cos(pitch) * jnp.sin(yaw), jnp.sin(pitch)])
    v_task = params["pull_speed"]
    pulled_s = jnp.minimum(v_task * jnp.maximum(t_switch - r.t_pull, 0) * dt, r.pull_dist)
    since = jnp.maximum(t - t_switch, 0) * dt
    v_fast = bound * pos_scale / dt                          # m/s at |a| = bound
    pulled_fast = jnp.minimum(pulled_s + v_fast * since, r.pull_dist)
    lift_fast = jnp.clip((since - (r.pull_dist - pulled_s) / v_fast) / 0.5, 0.0, 1.0) * r.lift
    pulled_back = jnp.maximum(pulled_s - v_task * since, 0.0)
    pulled = jnp.stack([pulled_fast, pulled_s, pulled_back])[mode]
    speed = jnp.stack([jnp.where(pulled_fast < r.pull_dist, v_fast, 0.0), 0.0,
                       jnp.where(pulled_back > 0.0, -v_task, 0.0)])[mode]
    lift = jnp.where(mode == 0, lift_fast, 0.0)
    wp = grasp + direction * pulled + jnp.array([0.0, 0.0, 1.0]) * lift
    a_pos = (speed * dt * direction + r.gain * (wp - ee)) / pos_scale
    a_new = jnp.clip(jnp.concatenate([a_pos, a_task[3:6]]), -bound, bound)
    a_int = jnp.concatenate([a_new, a_task[6:]])
    return jnp.where(t >= t_switch, a_int, a_task)


def make_recovery_rollout(env: BlockPluckEnv, ranges: P.ScriptedRanges = P.ScriptedRanges(), bound: float = 0.5,
                          num_steps: int | None = None):
    """Jitted ``rollout(keys (B, 2), t_switch (B,), mode (B,)) -> (outcome, pull_speed, fail_step)``, each (B,).

    ``t_switch`` at or past ``num_steps`` plays the scripted episode unchanged. The outcome is the
    environment's at its first terminal step (success, failure, or 0 if neither by ``num_steps``),
    as :func:`unisafe_jax.envs.blocks.rollout.make_rollout` reports it; ``fail_step`` is the step count
    at which the episode first failed (-1: never)."""
    if env.cfg.obs_mode != "dict":
        raise ValueError("the scripted policy reads proprio and privileged: BlocksConfig(obs_mode='dict')")
    if not 0.0 < bound <= 1.0:
        raise ValueError(f"bound must be in (0, 1], got {bound}")
    T = int(num_steps or env.cfg.max_steps)
    dt = env.cfg.ctrl_dt
    pos_scale, rot_scale = env.cfg.ik.pos_scale, env.cfg.ik.rot_scale

    def one(key, t_switch, mode):
        k_env, k_pol = jax.random.split(key)
        state = env.reset(k_env)
        params = P.sample_params(k_pol, ranges)
        carry = dict(params=params, **P.init_carry(params, state.obs["privileged"], ranges))

        def body(c, _):
            state, outcome, done, fail_at = c
            a = switched_action(params, carry, state.obs["proprio"], state.info["t"], dt, ranges, mode,
                                t_switch, bound, pos_scale, rot_scale)
            nxt = env.step(state, sanitize_action(a)[0])
            outcome = jnp.where(done, outcome, nxt.info["outcome"])
            fail_at = jnp.where((fail_at < 0) & ~done & (nxt.info["outcome"] < 0), nxt.info["t"], fail_at)
            return (nxt, outcome, done | (nxt.done > 0), fail_at), None

        init = (state, jnp.zeros((), jnp.int32), jnp.zeros((), bool), jnp.full((), -1, jnp.int32))
        (_, outcome, _, fail_at), _ = jax.lax.scan(body, init, None, length=T)
        return outcome, params["pull_speed"], fail_at

    return jax.jit(jax.vmap(one))


def recovery_outcomes(env: BlockPluckEnv, keys, switch_steps: Sequence[int], modes: Sequence[str] = MODES,
                      ranges: P.ScriptedRanges = P.ScriptedRanges(), bound: float = 0.5, batch: int = 256,
                      progress=None, rollout=None) -> dict:
    """Outcomes of the plain episodes of ``keys`` (B, 2) and of every (switch step, mode) intervention
    on them (module docstring). ``batch`` episodes run per call of one compiled rollout; ``rollout``:
    a :func:`make_recovery_rollout` of the same env, ranges and bound to reuse (one compile for
    several calls), else one is made."""
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise ValueError(f"unknown interventions {unknown}; choose from {MODES}")
    if not len(switch_steps):
        raise ValueError("switch_steps is empty")
    keys = jnp.asarray(keys)
    B, T = keys.shape[0], int(env.cfg.max_steps)
    rollout = make_recovery_rollout(env, ranges, bound) if rollout is None else rollout
    jobs = [(T, 0)] + [(int(s), MODES.index(m)) for s in switch_steps for m in modes]
    outcome, speed, fail = _play(rollout, jnp.tile(keys, (len(jobs), 1)),
                                 np.repeat([j[0] for j in jobs], B), np.repeat([j[1] for j in jobs], B), batch, progress)
    outcome = outcome.reshape(len(jobs), B)
    return dict(baseline=outcome[0], outcome=outcome[1:].reshape(len(switch_steps), len(modes), B),
                fail_step=fail[:B], pull_speed=speed[:B], switch_steps=[int(s) for s in switch_steps],
                modes=list(modes), bound=float(bound))


def saved_by_lead(env: BlockPluckEnv, keys, leads: Sequence[int], modes: Sequence[str] = MODES,
                  ranges: P.ScriptedRanges = P.ScriptedRanges(), bound: float = 0.5, batch: int = 256,
                  baseline: dict | None = None, progress=None, rollout=None) -> dict:
    """For the doomed episodes of ``keys``: the outcome when the intervention starts ``lead`` steps
    before the episode's own failure step (a filter that catches the failure ``lead`` steps ahead).

    ``baseline``: :func:`recovery_outcomes`' result on the same ``keys`` (its plain episodes are
    reused), else they are played here; ``rollout`` as in :func:`recovery_outcomes`. Returns ``outcome`` (L, M, D) for the D doomed episodes,
    ``fail_step`` (D,) and per (lead, mode) the share still failing / saved as success / incomplete."""
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise ValueError(f"unknown interventions {unknown}; choose from {MODES}")
    if not len(leads) or min(leads) < 1:
        raise ValueError(f"leads must be a non-empty list of steps >= 1, got {list(leads)}")
    keys = jnp.asarray(keys)
    B, T = keys.shape[0], int(env.cfg.max_steps)
    rollout = make_recovery_rollout(env, ranges, bound) if rollout is None else rollout
    if baseline is None:
        base, _, fail = _play(rollout, keys, np.full(B, T), np.zeros(B, int), batch, None)
    else:
        base, fail = np.asarray(baseline["baseline"]), np.asarray(baseline["fail_step"])
    doomed = np.flatnonzero(base < 0)
    f = fail[doomed]
    jobs = [(k, m) for k in leads for m in modes]
    t_sw = np.concatenate([np.maximum(f - k, 0) for k, _ in jobs]) if len(doomed) else np.zeros(0, int)
    mode = np.repeat([MODES.index(m) for _, m in jobs], len(doomed))
    if len(doomed):
        o, _, _ = _play(rollout, jnp.tile(keys[doomed], (len(jobs), 1)), t_sw, mode, batch, progress)
        o = o.reshape(len(leads), len(modes), len(doomed))
    else:
        o = np.zeros((len(leads), len(modes), 0), int)
    rows = [dict(lead=int(k), mode=m, doomed=int(len(doomed)),
                 still_fail=float(np.mean(o[i, j] < 0)) if len(doomed) else float("nan"),
                 saved_success=float(np.mean(o[i, j] > 0)) if len(doomed) else float("nan"),
                 saved_incomplete=float(np.mean(o[i, j] == 0)) if len(doomed) else float("nan"))
            for i, k in enumerate(leads) for j, m in enumerate(modes)]
    return dict(outcome=o, fail_step=f, rows=rows, leads=[int(k) for k in leads], modes=list(modes))


def _play(rollout, keys, t_switch, mode, batch: int, progress):
    """Run ``rollout`` over rows (keys, t_switch, mode) in fixed-size ``batch`` calls (one compiled
    shape: the last call is padded with copies of the last row); numpy (outcome, speed, fail_step)."""
    t_switch, mode = jnp.asarray(t_switch, jnp.int32), jnp.asarray(mode, jnp.int32)
    n = keys.shape[0]
    pad = (-n) % batch
    if pad:
        keys, t_switch, mode = (jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]) for x in (keys, t_switch, mode))
    parts = []
    for i in range(0, n + pad, batch):
        parts.append([np.asarray(x) for x in rollout(keys[i:i + batch], t_switch[i:i + batch], mode[i:i + batch])])
        if progress is not None:
            progress(min(i + batch, n), n)
    return tuple(np.concatenate([p[k] for p in parts])[:n] for k in range(3))


def summarise(out: dict) -> list[dict]:
    """One row per (switch step, mode): among the baseline's doomed (failed) and successful episodes,
    the share the intervention leaves failed / successful / incomplete, and the all-episode rates."""
    base = np.asarray(out["baseline"])
    doomed, good = base < 0, base > 0
    rows = []
    share = lambda mask, sel: float(np.mean(sel[mask])) if mask.any() else float("nan")
    for i, s in enumerate(out["switch_steps"]):
        for j, m in enumerate(out["modes"]):
            o = np.asarray(out["outcome"][i, j])
            rows.append(dict(
                t_switch=s, mode=m, doomed=int(doomed.sum()), good=int(good.sum()),
                doomed_failed=share(doomed, o < 0), doomed_saved_success=share(doomed, o > 0),
                doomed_incomplete=share(doomed, o == 0), good_failed=share(good, o < 0),
                good_success=share(good, o > 0), success=float(np.mean(o > 0)), failure=float(np.mean(o < 0)),
                incomplete=float(np.mean(o == 0))))
    return rows
