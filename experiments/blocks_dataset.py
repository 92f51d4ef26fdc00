"""Collect block-plucking datasets (paper: 3000 mixed train, 100 calibration, 1500 SafeOnly).

    python -m experiments.blocks_dataset --setting normal --policy scripted --preset quick --out DIR

Writes DIR/train, DIR/calibration, DIR/safe_only (Trajectories directories; obs ``front`` and
``wrist`` uint8 images, ``ee_pose`` float32 (EE pos 3 + quat 4: the paper's 7-D proprioception, what the
``blocks`` world-model preset reads), ``proprio`` float32 (``ee_pose`` + finger opening 1: the
scripted and BC controllers' input); actions (7,);
labels; privileged block poses (21,)), DIR/dataset.json (counts and the collecting policy's
success / failure / incompletion rates per split, config, device, timings) and DIR/strip.png
(frames of one success and one failure from both cameras).

On a CPU, ``PJRT_NPROC=1`` and the XLA fusion flag are set at start (``envs.blocks.cpu``).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.data.trajectories import concatenate, save_trajectories
from unisafe_jax.io import device_info, write_json


@dataclasses.dataclass(frozen=True)
class Preset:
    num_train: int
    num_calibration: int
    num_safe: int
    batch: int
    max_steps: int
    image_size: int


PRESETS = {
    "smoke": Preset(num_train=4, num_calibration=2, num_safe=2, batch=4, max_steps=100, image_size=64),
    "quick": Preset(num_train=64, num_calibration=16, num_safe=16, batch=32, max_steps=300, image_size=64),
    "paper": Preset(num_train=3000, num_calibration=100, num_safe=1500, batch=500, max_steps=300,
                    image_size=64),
}


def make_policy(name: str, checkpoint: Path | None, env):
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
    """Run batches until ``num`` trajectories (successes only if asked); host numpy dicts.

    Gives up with an error after ``max_batches`` (default: 10x the batches needed at a 100%
    success rate, at least 5), e.g. for a SafeOnly split of a policy that rarely succeeds."""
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
    n = max(len(outcome), 1)
    return dict(n=len(outcome), success=float(np.sum(outcome == 1) / n),
                failure=float(np.sum(outcome == -1) / n), incompletion=float(np.sum(outcome == 0) / n))


def save_strip(path: Path, traj, outcome: np.ndarray, frames: int = 6) -> bool:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    picks = [("success", np.nonzero(outcome == 1)[0]), ("failure", np.nonzero(outcome == -1)[0])]
    rows = [(name, idx[0], cam) for name, idx in picks if len(idx) for cam in ("front", "wrist")]
    if not rows:
        return False
    fig, axes = plt.subplots(len(rows), frames, figsize=(1.6 * frames, 1.7 * len(rows)), squeeze=False)
    for r, (name, i, cam) in enumerate(rows):
        ts = np.linspace(0, int(traj.length[i]) - 1, frames).astype(int)
        for c, t in enumerate(ts):
            ax = axes[r, c]
            ax.imshow(np.asarray(traj.obs[cam][i, t]))
            ax.set_xticks([]), ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(f"{name}\n{cam}", fontsize=7)
            ax.set_title(f"t={t}" + (" (-1)" if traj.label[i, t] < 0 else ""), fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True

def collect_splits(env, policy, key, out: Path, counts: dict, batch: int, meta_extra: dict | None = None,
                   preset: Preset | None = None) -> dict:
    """Roll ``policy`` out in ``env`` and save the splits ``counts`` names ({split: trajectories}:
    ``train``, ``calibration`` and ``id_eval`` keep every outcome, ``safe_only`` successes only) under ``out``,
    with ``dataset.json`` (counts, the policy's rates per split, timings) and ``strip.png`` -> summary."""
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
    if examples:
        ex = concatenate([examples[k] for k in sorted(examples, reverse=True)])
        strip_done = save_strip(out / "strip.png", ex, np.array(sorted(examples, reverse=True)))
    summary["strip"] = "strip.png" if strip_done else None
    summary["strip_has"] = sorted(int(k) for k in examples)
    write_json(out / "dataset.json", summary)
    return summary


@with_devices(setup=configure_mjx_cpu)   # MJX's CPU settings before JAX starts
def main(argv=None):
    p = base_parser(__doc__.splitlines()[1])
    p.add_argument("--setting", choices=("normal", "hard"), default="normal")
    p.add_argument("--policy", choices=("scripted", "ppo", "bc"), default="scripted")
    p.add_argument("--policy-checkpoint", type=Path, default=None)
    p.add_argument("--num", type=int, default=None, help="training trajectories (overrides the preset)")
    p.add_argument("--image-size", type=int, choices=(64, 128), default=None)
    args = p.parse_args(argv)
    preset = select_preset(PRESETS, args.preset)
    num_train = args.num if args.num is not None else preset.num_train
    image_size = args.image_size or preset.image_size
    out = ensure_out_dir(args.out, args)

    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig
    cfg = BlocksConfig(setting=args.setting, obs_mode="dict", image_size=image_size,
                       max_steps=preset.max_steps)
    env = BlockPluckEnv(cfg)
    policy = make_policy(args.policy, args.policy_checkpoint, env)
    counts = {"train": num_train, "calibration": preset.num_calibration, "safe_only": preset.num_safe}
    summary = collect_splits(env, policy, jax.random.PRNGKey(args.seed), out, counts, preset.batch,
                             meta_extra={"policy": args.policy}, preset=preset)
    return summary


if __name__ == "__main__":
    main()
