"""Offline Dubins dataset (expert + random, or OOD-only) with a held-out calibration split.

    python -m experiments.dubins_dataset --setting obstacle --num-expert 1000 --num-random 50 --out runs/data_obstacle

Writes DIR/train/, DIR/calibration/, DIR/id_eval/ (held-out ID trajectories for the false-positive
rate at epsilon_hat; calibration keeps all of its N) and DIR/ood_eval/ (ood_only) in the
``unisafe_jax.data.trajectories`` format, DIR/groundtruth.npz (the GT used), DIR/dataset.json
(trajectories, transitions, fraction_failure, fraction_gt_unsafe, per split, ...) and PNGs:
observations.png, visitation.png, value_slices.png.
"""

from __future__ import annotations

import time

import jax
from tqdm.auto import tqdm

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.data.dubins import SETTINGS, dataset_stats, make_dubins_dataset, setting_failure
from unisafe_jax.data.trajectories import save_trajectories
from unisafe_jax.groundtruth.grid import load_groundtruth, solve_dubins
from unisafe_jax.io import device_info, write_json

PRESETS = {
    "smoke": dict(num_expert=6, num_random=2, num_calibration=4, image_size=64, grid=17),
    "quick": dict(num_expert=100, num_random=10, num_calibration=50, image_size=64, grid=51),
    "paper": dict(num_expert=1000, num_random=50, num_calibration=500, image_size=128, grid=51),
}


@with_devices
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--setting", choices=sorted(SETTINGS), default="obstacle")
    p.add_argument("--num-expert", type=int, default=None)
    p.add_argument("--num-random", type=int, default=None, help="default: preset's (0 for ood_only)")
    p.add_argument("--num-calibration", type=int, default=None)
    p.add_argument("--num-ood-eval", type=int, default=None, help="ood_only: band-entering eval trajectories")
    p.add_argument("--num-id-eval", type=int, default=None,
                   help="held-out ID evaluation trajectories (default: num_calibration // 5; 0: none)")
    p.add_argument("--image-size", type=int, default=None, choices=(64, 128))
    p.add_argument("--grid", type=int, default=None, help="GT grid points per axis (if --gt is not given)")
    p.add_argument("--gt", default=None, help="groundtruth.npz from experiments.dubins_groundtruth")
    p.add_argument("--max-len", type=int, default=100)
    args = p.parse_args(argv)
    pre = dict(select_preset(PRESETS, args.preset))
    for k in ("num_expert", "num_random", "num_calibration", "image_size", "grid"):
        if getattr(args, k) is not None:
            pre[k] = getattr(args, k)
    if args.setting == "ood_only" and args.num_random is None:
        pre["num_random"] = 0
    for k in ("num_expert", "num_calibration"):
        if pre[k] < 1:
            p.error(f"--{k.replace('_', '-')} must be >= 1, got {pre[k]}")
    if pre["num_random"] < 0:
        p.error(f"--num-random must be >= 0, got {pre['num_random']}")
    if args.setting == "ood_only" and pre["num_random"]:
        p.error("--setting ood_only takes no random trajectories (they would enter the bands): --num-random 0")
    if args.num_id_eval is not None and args.num_id_eval < 0:
        p.error(f"--num-id-eval must be >= 0, got {args.num_id_eval}")
    if args.max_len < 2:
        p.error(f"--max-len must be >= 2 (a transition needs two steps), got {args.max_len}")
    if pre["grid"] < 3:
        p.error(f"--grid must be >= 3, got {pre['grid']}")
    out = ensure_out_dir(args.out, args)
    failure = setting_failure(args.setting)

    t0 = time.perf_counter()
    if args.gt:
        gt = load_groundtruth(args.gt)
        if gt.failure != failure:
            p.error(f"--gt {args.gt} is for failure {gt.failure!r}; setting {args.setting!r} needs {failure!r}")
    else:
        n = pre["grid"]
        print(f"solving the {failure!r} ground truth on {n}^3 ...", flush=True)
        gt = solve_dubins(failure, (n, n, n))
    gt.save(out / "groundtruth.npz")
    t_gt = time.perf_counter() - t0

    t0 = time.perf_counter()
    splits = make_dubins_dataset(args.setting, pre["num_expert"], pre["num_random"], pre["num_calibration"],
                                 image_size=pre["image_size"], seed=args.seed, gt=gt, max_len=args.max_len,
                                 num_ood_eval=args.num_ood_eval, num_id_eval=args.num_id_eval, progress=True)
    t_collect = time.perf_counter() - t0
    for name, traj in tqdm(splits.items(), desc="write splits"):
        save_trajectories(out / name, traj)
    stats = dataset_stats(splits, gt)

    from experiments._plots_dubins import plot_observation_strip, plot_value_slices, plot_visitation
    plot_observation_strip(splits["train"], out / "observations.png")
    plot_visitation(splits["train"], gt, out / "visitation.png")
    plot_value_slices(gt, out / "value_slices.png")
    if "ood_eval" in splits:
        plot_observation_strip(splits["ood_eval"], out / "observations_ood_eval.png")

    summary = {
        **stats, "setting": args.setting, "failure": failure, "image_size": pre["image_size"],
        "num_expert": pre["num_expert"], "num_random": pre["num_random"],
        "num_calibration": pre["num_calibration"], "seed": args.seed, "max_len": args.max_len,
        "expert_rejected": {k: v.meta.get("rejected") for k, v in splits.items()},
        "groundtruth": {"grid": list(gt.grid), "info": gt.info, "source": args.gt or "solved"},
        "seconds": {"groundtruth": t_gt, "collect_and_render": t_collect},
        "preset": args.preset, "device": device_info(),
    }
    write_json(out / "dataset.json", summary)
    print(f"{args.setting}: trajectories {stats['trajectories']}, transitions {stats['transitions']}, "
          f"failure {stats['fraction_failure']:.4f}, GT-unsafe {stats['fraction_gt_unsafe']:.4f} "
          f"({t_collect:.1f} s on {jax.default_backend()}) -> {out}")
    return summary


if __name__ == "__main__":
    main()
