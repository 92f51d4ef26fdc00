"""Collect block-plucking datasets (paper: 3000 mixed train, 100 calibration, 1500 SafeOnly).

    python -m experiments.blocks_dataset --setting normal --policy scripted --preset quick --out DIR

Writes DIR/train, DIR/calibration, DIR/safe_only (Trajectories directories; obs ``front`` and
``wrist`` uint8 images, ``ee_pose`` float32 (EE pos 3 + quat 4: the paper's 7-D proprioception, what the
``blocks`` world-model preset reads), ``proprio`` float32 (``ee_pose`` + finger opening 1: the
scripted and BC controllers' input); actions (7,);
labels; privileged block poses (21,)), DIR/dataset.json (counts and the collecting policy's
success / failure / incompletion rates per split, config, device, timings) and DIR/strip.png
(frames of one success and one failure from both cameras).

The collection is :func:`unisafe_jax.data.blocks.collect_splits`; the picture
``experiments._plots_blocks.save_strip``. On a CPU, ``PJRT_NPROC=1`` and the XLA fusion flag are set
at start (``envs.blocks.cpu``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.data.blocks import collect_splits, make_policy
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu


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
    from experiments._plots_blocks import save_strip
    summary = collect_splits(env, policy, jax.random.PRNGKey(args.seed), out, counts, preset.batch,
                             meta_extra={"policy": args.policy}, preset=preset, strip=save_strip)
    return summary


if __name__ == "__main__":
    main()
