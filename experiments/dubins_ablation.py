"""Dataset-size ablation on the Dubins obstacle (paper appendix table): 1000 expert trajectories
plus {0, 10, 50, 100, 500, 1000} random ones; LatentSafe vs UNISafe.

    python -m experiments.dubins_ablation --preset quick --out runs/dubins_ablation

Per size: safe / unsafe / failure percentages of the training states (ground truth), the
failure classifier's held-out accuracy, and the B.Acc of sign(max_a Q) vs the ground truth for
LatentSafe and UNISafe (results.md, and ablation.png: B.Acc against the count beside the paper's).
The quick preset scales the counts by 1/10 (100 expert + {0, 1, 5, 10, 50,
100} random); smoke uses two sizes.
"""

from __future__ import annotations

from pathlib import Path

from experiments import _dubins_pipeline as P
from experiments import _dubins_loop as L
from experiments import _dubins_tables as T
from experiments import _paper_numbers
from unisafe_jax.cli import base_parser, with_devices
from unisafe_jax.io import read_json

PAPER_SIZES = (0, 10, 50, 100, 500, 1000)
SIZES_BY_PRESET = {"smoke": (0, 2), "quick": (0, 1, 5, 10, 50, 100), "paper": PAPER_SIZES}
VARIANTS = ("latentsafe", "unisafe")


def markdown(summary: dict, sizes, seeds, counts) -> str:
    header = "| | " + " | ".join(f"**{n}**" for n in counts) + " |"
    lines = [f"# Dubins dataset-size ablation — preset `{sizes.stage_preset}`, seeds {list(seeds)}", "",
             f"{sizes.num_expert} expert trajectories + N random (columns).", "", header,
             "|---|" + "---|" * len(counts)]
    rows = [("safe_pct", "Safe (%)", 1), ("unsafe_pct", "Unsafe (%)", 1), ("failure_pct", "Failure (%)", 1),
            ("failure_classifier_acc", "Failure classifier (Acc.)", 2),
            ("failure_classifier_bacc", "Failure classifier (B.Acc.)", 2),
            ("held_failure_steps", "Held-out failure steps", 0),
            ("latentsafe_bacc", "B.Acc (LatentSafe)", 2), ("unisafe_bacc", "B.Acc (UNISafe)", 2),
            ("latentsafe_fpr", "FPR (LatentSafe)", 2), ("unisafe_fpr", "FPR (UNISafe)", 2)]
    paper_cols = PAPER_SIZES if len(counts) == len(PAPER_SIZES) else None
    for key, label, d in rows:
        lines.append(f"| {label} (ours) | " + " | ".join(T.fmt(summary[n], key, d) for n in counts) + " |")
        if paper_cols and key in _paper_numbers.ABLATION[PAPER_SIZES[0]]:
            lines.append(f"| {label} (paper, N = {', '.join(map(str, PAPER_SIZES))}) | " +
                         " | ".join(T.paper_fmt(_paper_numbers.ABLATION[n][key]) for n in paper_cols) + " |")
    lines += ["", "Quick/smoke presets scale the counts; the paper row is aligned by position. The failure "
              "classifier is scored on the ID trajectories held out of world-model training: where they hold no "
              "failure step its accuracy only counts \"safe\" calls and its balanced accuracy is undefined (–). "
              "Positive = safe; FPR = unsafe states called safe."]
    return "\n".join(lines) + "\n"


@with_devices
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--random", default=None, help="comma-separated numbers of random trajectories")
    p.add_argument("--progress", action="store_true")
    P.add_budget_args(p)
    P.add_uq_method_arg(p)
    args = p.parse_args(argv)
    sizes = P.sizes_from_args(args)
    args.uq_method = P.uq_method_for(sizes.stage_preset, args.uq_method)
    counts = SIZES_BY_PRESET[args.preset] if args.random is None else tuple(int(x) for x in args.random.split(","))
    if any(c < 0 for c in counts):
        p.error("--random counts must be >= 0")
    from experiments._budget import dataset_trajectories
    run = L.start(p, args, sizes, "obstacle", "dubins_ablation", variants=2 * len(counts), methods=len(counts),
                  vmapped=False, world_models=args.seeds * len(counts), rollouts=False,
                  datasets=[dataset_trajectories(sizes, "obstacle", n) for n in counts for _ in range(args.seeds)])
    out, seeds, pipe, gt_rec, gt = run.out, run.seeds, run.pipe, run.gt_rec, run.gt

    per_seed = {n: [] for n in counts}
    shared = {}   # what both methods of one world model share in the evaluation (L.evaluate)
    for n in counts:
        for seed in seeds:
            data = pipe.dataset("obstacle", gt_rec, seed, num_random=n)
            stats = read_json(Path(data["dir"]) / "dataset.json")
            wm = pipe.world_model(data, seed)
            head = wm["summary"].get("failure_head") or {}   # recorded before the head's report: count unknown
            uq = pipe.uncertainty(wm, data, args.uq_method, seed)
            row = {"seed": seed, "num_random": n,
                   "failure_pct": 100.0 * float(stats["per_split"]["train"]["fraction_failure"]),
                   "unsafe_pct": 100.0 * float(stats["per_split"]["train"]["fraction_gt_unsafe"]),
                   "failure_classifier_acc": wm["summary"]["failure_accuracy"],
                   # undefined (NaN) where the held-out split has no failure step
                   "failure_classifier_bacc": float("nan") if wm["summary"].get("failure_balanced_accuracy") is None
                   else float(wm["summary"]["failure_balanced_accuracy"]),
                   "held_failure_steps": head.get("held_failure_steps", float("nan"))}
            row["safe_pct"] = 100.0 - row["unsafe_pct"]
            for v in VARIANTS:
                reach = pipe.reachability(wm, data, v, seed, "obstacle", uq=uq if v == "unisafe" else None)
                res = L.evaluate(out, f"{v}_r{n}_s{seed}", gt, pipe.obj(wm), pipe.obj(reach), "obstacle",
                                 sizes, seed, rollouts=False, shared=shared, progress=pipe.progress)
                row[f"{v}_bacc"] = res["balanced_accuracy"]
                row[f"{v}_fpr"] = res["fpr"]
            per_seed[n].append(row)
            P.log(f"[random {n} seed {seed}] failure {row['failure_pct']:.1f}%  classifier "
                  f"{row['failure_classifier_acc']}  LatentSafe {row['latentsafe_bacc']:.3f}  "
                  f"UNISafe {row['unisafe_bacc']:.3f}")

    summary = T.summarize(per_seed)
    from experiments._plots_dubins import plot_ablation

    plot_ablation(summary, counts, _paper_numbers.ABLATION, out / "ablation.png")
    return run.finish({"uq_method": args.uq_method, "random_counts": list(counts), "per_seed": {str(k): v for k, v in per_seed.items()},
                       "summary": {str(k): v for k, v in summary.items()}, "paper": _paper_numbers.ABLATION},
                      markdown(summary, sizes, seeds, counts))


if __name__ == "__main__":
    main()
