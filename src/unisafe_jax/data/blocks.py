"""Block-plucking datasets: batched MJX rollouts of a task policy, collected and saved split by split.

:func:`collect` runs ``batch`` environments at a time (``envs.blocks.rollout.make_rollout``) until it
has ``num`` trajectories (successes only, for the SafeOnly split), trimmed to the longest one kept;
:func:`collect_splits` does so for every split with its own key and writes each under ``out``
(``unisafe_jax.data.trajectories`` format) with ``dataset.json``; :func:`make_policy` is the task
policy by name (the noisy scripted controller, or PPO / BC from a checkpoint). The stage CLI is
``experiments.blocks_dataset``; the block pipeline (``experiments._blocks_pipeline``) calls the same.

A split holds obs ``front`` and ``wrist`` uint8 images (N, T, H, W, 3), ``ee_pose`` float32 (N, T, 7)
(EE pos 3 + quat 4: the paper's 7-D proprioception, what the ``blocks`` world-model preset reads),
``proprio`` float32 (N, T, 8) (``ee_pose`` + finger opening 1: the scripted and BC controllers'
input); actions (N, T, 7); labels (N, T) (-1 at failure steps); privileged block poses (N, T, 21);
the task reward. Outcomes per trajectory: 1 success, -1 failure, 0 incomplete.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from unisafe_jax.data.trajectories import concatenate, save_trajectories
from unisafe_jax.io import device_info, write_json


def make_policy(name: str, checkpoint: Path | None, env):
    """The task policy ``name`` for ``env``: ``scripted`` (the noisy scripted controller), ``ppo`` or
    ``bc`` (restored from ``checkpoint``, which they need); ``ValueError`` otherwise."""
    from unisafe_jax.envs.blocks import policies
    if name == "scripted":
        return policies.ScriptedPolicy(dt=env.cfg.ctrl_dt)
    if checkpoint is None:
        raise ValueError(f"--policy {name} needs --policy-checkpoint (train it first)")
    if name == "ppo":
        from unisafe_jax.envs.blocks import ppo
        return ppo.load_policy(checkpoint, env)
    if name == "bc":
        from unisafe_jax.envs.blocks import bc
        return bc.load_policy(checkpoint, env)
    raise ValueError(f"unknown policy {name!r}")


def collect(rollout, key, num: int, batch: int, successes_only: bool = False,
            max_batches: int | None = None):
    """Run batches of ``batch`` environments until ``num`` trajectories (successes only if asked) ->
    (Trajectories (num, T_max, ...) trimmed to the longest kept, or None if none was kept; kept
    outcomes (num,); outcomes of every rollout run (batches * batch,)), as host numpy.

    Stops after ``max_batches`` (default: 10x the batches needed at a 100% success rate, at least 5)
    with a warning and what it has, e.g. for a SafeOnly split of a policy that rarely succeeds."""
    if max_batches is None:
        max_batches = max(5, 10 * -(-num // batch))
    from unisafe_jax.envs.blocks.rollout import to_trajectories
    parts, have, tried, outcomes = [], 0, 0, []
    while have < num:
        if tried >= max_batches:
            print(f"[blocks_dataset] WARNING: only {have}/{num} trajectories after {tried} batches")
            break
        key, sub = jax.random.split(key)
        out = jax.device_get(rollout(jax.random.split(sub, batch)))
        tried += 1
        outcomes.append(np.asarray(out["outcome"]))
        keep = np.nonzero(np.asarray(out["outcome"]) == 1)[0] if successes_only else np.arange(batch)
        keep = keep[: num - have]
        if len(keep):
            traj = to_trajectories(out).select(keep)
            parts.append((traj, np.asarray(out["outcome"])[keep]))
            have += len(keep)
    if not parts:
        return None, np.zeros(0, np.int32), np.concatenate(outcomes)
    traj = concatenate([p[0] for p in parts])
    t_max = int(traj.length.max())
    traj = _trim(traj, t_max)
    return traj, np.concatenate([p[1] for p in parts]), np.concatenate(outcomes)


def _trim(traj, t_max):
    from unisafe_jax.data.trajectories import Trajectories
    cut = lambda x: np.asarray(x)[:, :t_max]
    return Trajectories(obs={k: cut(v) for k, v in traj.obs.items()}, action=cut(traj.action),
                        label=cut(traj.label), state=cut(traj.state), is_first=cut(traj.is_first),
                        is_last=cut(traj.is_last), length=np.asarray(traj.length), meta=dict(traj.meta),
                        reward=None if traj.reward is None else cut(traj.reward))


def rates(outcome: np.ndarray) -> dict:
    """Count ``n`` and the success / failure / incompletion shares of outcomes (N,) in {1, -1, 0}."""
    n = max(len(outcome), 1)
    return dict(n=len(outcome), success=float(np.sum(outcome == 1) / n),
                failure=float(np.sum(outcome == -1) / n), incompletion=float(np.sum(outcome == 0) / n))


def collect_splits(env, policy, key, out: Path, counts: dict, batch: int, meta_extra: dict | None = None,
                   preset: Any = None, strip: Callable | None = None) -> dict:
    """Roll ``policy`` out in ``env`` and save the splits ``counts`` names ({split: trajectories}:
    ``train``, ``calibration`` and ``id_eval`` keep every outcome, ``safe_only`` successes only) under ``out``,
    with ``dataset.json`` (counts, the policy's rates per split, timings) and ``strip.png`` -> summary.

    Each split is saved as soon as it is collected (one split in memory at a time). ``preset``: any
    JSON-able record of the sizes, kept in dataset.json. ``strip(path, trajectories, outcome) -> bool``
    draws one success and one failure (``experiments._plots_blocks.save_strip``) into ``strip.png``;
    None: no picture (dataset.json's ``strip`` is null)."""
    from unisafe_jax.envs.blocks.rollout import make_rollout

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = env.cfg
    rollout = make_rollout(env, policy)
    meta = dict(env="blocks", setting=cfg.setting, image_size=cfg.image_size,
                max_steps=cfg.max_steps, control_hz=1.0 / cfg.ctrl_dt,
                action_space="ee delta pose (3 pos, 3 rotvec) + gripper, [-1, 1]",
                state="c1, c2, c3 (pos 3, quat 4)", proprio="ee pos 3, quat 4 (w,x,y,z), gripper 1",
                ee_pose="ee pos 3, quat 4 (w,x,y,z): the world model's proprioception")
    meta.update(meta_extra or {})
    summary = dict(config=cfg, preset=preset, batch=batch, device=device_info(), splits={})
    examples = {}
    names = [n for n in counts if n != "id_eval"]
    split_keys = dict(zip(names, jax.random.split(key, len(names))))
    if "id_eval" in counts:   # its own key: adding the split leaves the other splits' trajectories unchanged
        split_keys["id_eval"] = jax.random.fold_in(key, 30)
        names.append("id_eval")
    for name, k in ((n, split_keys[n]) for n in names):
        num, safe = counts[name], name == "safe_only"
        if num <= 0:
            continue
        t0 = time.time()
        traj, kept_outcome, all_outcome = collect(rollout, k, num, batch, successes_only=safe)
        if traj is None:
            summary["splits"][name] = dict(count=0, requested=num, policy_rates=rates(all_outcome),
                                           seconds=time.time() - t0)
            print(f"[blocks_dataset] {name}: nothing collected (policy rates {rates(all_outcome)})")
            continue
        traj = dataclasses.replace(traj, meta=dict(meta, split=name))
        save_trajectories(out / name, traj)
        summary["splits"][name] = dict(count=traj.num, requested=num, steps=traj.num_steps,
                                       rates_kept=rates(kept_outcome),
                                       policy_rates=rates(all_outcome),
                                       failure_label_steps=int(np.sum(traj.label == -1)),
                                       seconds=time.time() - t0)
        for want in (1, -1):  # one success and one failure for the strip, from any split
            hit = np.nonzero(kept_outcome == want)[0]
            if want not in examples and len(hit):
                examples[want] = traj.select(hit[:1])
        print(f"[blocks_dataset] {name}: {traj.num} trajectories, policy rates {rates(all_outcome)} "
              f"({time.time() - t0:.0f} s)", flush=True)
    strip_done = False
    if examples and strip is not None:
        ex = concatenate([examples[k] for k in sorted(examples, reverse=True)])
        strip_done = strip(out / "strip.png", ex, np.array(sorted(examples, reverse=True)))
    summary["strip"] = "strip.png" if strip_done else None
    summary["strip_has"] = sorted(int(k) for k in examples)
    write_json(out / "dataset.json", summary)
    return summary


__all__ = ["make_policy", "collect", "rates", "collect_splits"]
