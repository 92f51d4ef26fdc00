"""Dubins car with the disc obstacle: LatentSafe vs UNISafe (paper appendix table).

    python -m experiments.dubins_obstacle --preset quick --seeds 3 --out runs/dubins_obstacle

Pipeline per seed: grid ground truth -> 1000 expert + 50 random trajectories (+500 calibration)
-> world model -> ensemble (log |JRD|; quick: pairwise C-S, see P.DEFAULT_UQ_METHOD) + conformal
epsilon_hat -> DDQN in imagination for LatentSafe
(l_z only) and UNISafe (min(l_z, kappa (eps - u)), no OOD term outside the box) -> evaluation:
FPR, precision, B.Acc of sign(max_a Q) vs the ground truth (positive = safe) over an (x, y, theta)
grid, and closed-loop safe rates of pi_safe from GT-safe initial states ("total") and from the
"challenging" subset (GT-safe, within 0.4 of the disc and heading at it within ±30°).

Writes results.json, results.md (ours beside the paper's), value_slices.png,
uncertainty_heatmaps.png, calibration_histogram.png and ``filter_unisafe/`` (the first seed's UNISafe
filter: ``unisafe_jax.filter.load_filter(DIR / "filter_unisafe")``); stage outputs under
DIR/stages/ are reused when their configuration is unchanged.
"""

from __future__ import annotations

import time
from pathlib import Path
import numpy as np

from experiments import _dubins_pipeline as P
from experiments import _dubins_loop as L
from experiments import _dubins_tables as T
from experiments import _paper_numbers
from experiments._plots_results import calibration_histogram, uncertainty_heatmaps, value_slices
from unisafe_jax.cli import base_parser, with_devices

VARIANTS = ("latentsafe", "unisafe")
VALUE_EPSILONS = L.VALUE_EPSILONS


def per_theta_lines(per_seed: dict) -> list[str]:
    """B.Acc per theta slice, mean over seeds: does the learned value depend on heading?"""
    out = ["", "B.Acc. of sign(max_a Q) per heading slice (mean over seeds):", "",
           "| Method | " + " | ".join(f"θ = {np.degrees(t['theta']):.0f}°" for t in per_seed[VARIANTS[0]][0]["per_theta"])
           + " |", "|---|" + "---|" * len(per_seed[VARIANTS[0]][0]["per_theta"])]
    for v in VARIANTS:
        rows = np.array([[t["balanced_accuracy"] for t in r["per_theta"]] for r in per_seed[v]])
        out.append(f"| {v} | " + " | ".join(f"{x:.2f}" for x in np.nanmean(rows, 0)) + " |")
    return out


def world_model_lines(per_seed: dict) -> list[str]:
    """Per seed: does imagination drive the car (action response, car error where drawn, vanished
    share, beside a car standing still) and does the failure head separate the classes."""
    return T.world_model_table([r.get("world_model") or {} for r in per_seed[VARIANTS[0]]],
                               [r["seed"] for r in per_seed[VARIANTS[0]]])


def markdown(summary: dict, sizes, seeds, eps: list, floor: dict, per_seed: dict | None = None,
             uq_method: str = P.JRD_METHOD) -> str:
    cols = [("fpr", "FPR ↓"), ("precision", "Pre. ↑"), ("balanced_accuracy", "B.Acc. ↑"),
            ("safe_total", "Safe (total) ↑"), ("safe_challenging", "Safe (challenging) ↑"),
            ("fpr_min", "FPR min ↓"), ("balanced_accuracy_min", "B.Acc. min ↑")]
    lines = [f"# Dubins car, disc obstacle — preset `{sizes.stage_preset}`, seeds {list(seeds)}", "",
             f"Data: {sizes.num_expert} expert + {sizes.num_random} random trajectories, "
             f"{sizes.num_calibration} calibration; images {sizes.image_size}²; "
             f"UNISafe's uncertainty: {P.UQ_LABELS.get(uq_method, uq_method)}"
             + (" (the quick preset's choice; the paper's is log |JRD|: `--uq-method jrd_abs`)"
                if uq_method != P.JRD_METHOD else " (the paper's)")
             + f"; ε̂ per seed: {', '.join(f'{e:.3f}' for e in eps)}.", "",
             "| Method | " + " | ".join(c[1] for c in cols) + " |",
             "|---|" + "---|" * len(cols)]
    names = {"latentsafe": "LatentSafe (w/o F_ood)", "unisafe": "UNISafe (w/ F_ood)"}
    for v in VARIANTS:
        lines.append(f"| {names[v]} (ours) | " + " | ".join(T.fmt(summary[v], c[0], 2) for c in cols) + " |")
        paper = _paper_numbers.OBSTACLE[v]
        lines.append(f"| {names[v]} (paper) | " + " | ".join(T.paper_fmt(paper.get(c[0])) for c in cols) + " |")
    lines += ["", "Positive = safe; FPR = unsafe states called safe. Mean ± std over seeds.", "", T.floor_line(floor)]
    if sizes.stage_preset != "paper":
        lines += ["", f"`{sizes.stage_preset}` departs from the paper's sizes and settings to run on a CPU "
                  "(data, image size, world-model size and steps, ensemble width, DDQN updates, the UNISafe "
                  "score): see the comment above "
                  "`SIZES` in `experiments/_dubins_pipeline.py`; `--preset paper` keeps the paper's."]
    if per_seed:
        lines += wrong_choice_lines(per_seed) + per_theta_lines(per_seed) + world_model_lines(per_seed)
    return "\n".join(lines) + "\n"


def wrong_choice_lines(per_seed: dict) -> list[str]:
    """Per method and seed: how often the closed loop's own action took a savable car into the
    GT-unsafe set (evaluation.dubins.choice_errors), from all starts and from the challenging ones."""
    first = per_seed[VARIANTS[0]][0].get("wrong_choice") or {}
    if not first.get("total"):
        return []
    f = lambda x: "–" if x is None or not np.isfinite(x) else f"{x:.2f}"
    g = lambda x: "–" if x is None or not np.isfinite(x) else f"{x:g}"
    out = ["", "Closed loop, judged step by step by the ground truth: the share of rollouts in which π_safe chose an "
           "action leading into the GT-unsafe set while another kept the car safe (a wrong choice), the share making "
           "it at the first step (beside a uniformly random first action's: a value that cannot tell the actions "
           "apart), the median step of the first one, and the share of the unsafe rollouts that made one.", "",
           "| Method | seed | wrong choice, all starts | of unsafe | wrong choice, challenging | at step 0 (random) | median step | of unsafe |",
           "|---|---|---|---|---|---|---|---|"]
    for v in VARIANTS:
        for r in per_seed[v]:
            t = (r.get("wrong_choice") or {}).get("total") or {}
            c = (r.get("wrong_choice") or {}).get("challenging") or {}
            out.append(f"| {v} | {r['seed']} | {f(t.get('rate'))} | {f(t.get('of_unsafe'))} | {f(c.get('rate'))} | "
                       f"{f(c.get('first_step'))} ({f(c.get('first_step_chance'))}) | {g(c.get('median_step'))} | {f(c.get('of_unsafe'))} |")
    return out


@with_devices
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1, help="number of seeds (seed, seed+1, ...)")
    p.add_argument("--progress", action="store_true", help="progress bars inside every stage")
    P.add_budget_args(p)
    P.add_data_args(p)
    P.add_uq_method_arg(p)
    L.add_value_epsilon_arg(p)
    args = p.parse_args(argv)
    sizes = P.sizes_from_args(args)
    return run(L.start(p, args, sizes, "obstacle", "dubins_obstacle"), sizes,
               P.uq_method_for(sizes.stage_preset, args.uq_method), value_epsilon=args.value_epsilon)


def experiment(sizes: P.Sizes, out, seeds=(0,), uq_method: str | None = None, progress: bool = False,
               value_epsilon: str = "posterior") -> dict:
    """The whole obstacle experiment from Python: ``experiment(P.SIZES["quick"], "runs/obstacle",
    seeds=[0, 1, 2])`` (stages cached under ``out/stages``; ``uq_method`` None: the preset's, see
    ``P.DEFAULT_UQ_METHOD``; ``value_epsilon``: see ``--value-epsilon``). Returns results.json's dict."""
    uq_method = P.uq_method_for(sizes.stage_preset, uq_method)
    if value_epsilon not in VALUE_EPSILONS:
        raise ValueError(f"unknown value_epsilon {value_epsilon!r}; choose one of {VALUE_EPSILONS}")
    return run(L.start_run(sizes, out, seeds, "obstacle", "dubins_obstacle", progress=progress), sizes, uq_method,
               value_epsilon=value_epsilon)


def value_epsilons(pipe, wms: list, datas: list, us: list, sizes: P.Sizes) -> tuple[list[float], list[dict]]:
    """Per seed, the threshold calibrated on imagined ID rollouts of the calibration split and its report
    (:func:`experiments._dubins_loop.imagined_value_epsilon`)."""
    pairs = [L.imagined_value_epsilon(pipe, wm, data, u, sizes) for wm, data, u in zip(wms, datas, us)]
    return [e for e, _ in pairs], [r for _, r in pairs]


def run(ctx: L.Run, sizes: P.Sizes, uq_method: str, value_epsilon: str = "posterior") -> dict:
    """LatentSafe and UNISafe on every seed of ``ctx``; writes results, pictures and a saved filter.
    ``value_epsilon="imagined"``: UNISafe's value trains with the imagination-calibrated threshold
    (one DDQN per seed, stage tag ``_epsimg``); ``"per_kind"``: that threshold for the imagined transitions and
    eps_hat for each rollout's first, posterior one (``_epskind``); the evaluation and the filter keep eps_hat."""
    out, seeds, pipe, gt_rec, gt = ctx.out, ctx.seeds, ctx.pipe, ctx.gt_rec, ctx.gt
    per_seed = {v: [] for v in VARIANTS}
    eps_list, evals, cal_scores = [], {}, None
    datas = [pipe.dataset("obstacle", gt_rec, seed) for seed in seeds]
    wms = pipe.world_models(datas, seeds)                    # several seeds: one vmapped training
    uqs = [pipe.uncertainty(wm, data, uq_method, seed) for wm, data, seed in zip(wms, datas, seeds)]
    us = [pipe.obj(uq) for uq in uqs]
    eps_list = [float(u.epsilon_hat) for u in us]
    reaches = {"latentsafe": pipe.reachability_seeds(wms, datas, "latentsafe", seeds, "obstacle")}
    value_eps, value_eps_reports = None, None
    if value_epsilon != "posterior":
        value_eps, value_eps_reports = value_epsilons(pipe, wms, datas, us, sizes)
        reaches["unisafe"] = []
        for wm, data, seed, uq, e, e_hat in zip(wms, datas, seeds, uqs, value_eps, eps_list):
            P.log(f"[seed {seed}] value threshold on imagined ID rollouts: {e:.3f} (posterior eps_hat {e_hat:.3f})")
            eps, over, tag = L.value_epsilon_stage(value_epsilon, e, e_hat)
            reaches["unisafe"].append(pipe.reachability(wm, data, "unisafe", seed, "obstacle", uq=uq, epsilon=eps,
                                                        tag=tag, **over))
    else:
        reaches["unisafe"] = pipe.reachability_seeds(wms, datas, "unisafe", seeds, "obstacle", uqs=uqs)
    shared = {}   # the grid's latents, l_z, u, V_gt and the starts: once per seed, for both methods
    for i, seed in enumerate(seeds):
        for v in VARIANTS:
            t0 = time.perf_counter()
            res = L.evaluate(out, f"{v}_s{seed}", gt, pipe.obj(wms[i]), pipe.obj(reaches[v][i]), "obstacle", sizes,
                             seed, uncertainty=us[i], epsilon=eps_list[i], shared=shared,
                             progress=pipe.progress)
            res["eval_seconds"] = time.perf_counter() - t0
            res["seed"] = seed
            res["failure_classifier_accuracy"] = wms[i]["summary"]["failure_accuracy"]
            res["car_error"] = wms[i]["summary"].get("car_error")
            res["world_model"] = {k: wms[i]["summary"].get(k) for k in ("car_error", "action_response", "pose_probe", "failure_head")}
            per_seed[v].append(res)
            P.log(f"[{v} seed {seed}] B.Acc {res['balanced_accuracy']:.3f} FPR {res['fpr']:.3f} "
                  f"(min: {res['balanced_accuracy_min']:.3f} / {res['fpr_min']:.3f}) "
                  f"safe {res['safe_total']:.3f} / challenging {res['safe_challenging']:.3f}")
            if seed == seeds[0]:
                evals[v] = dict(np.load(out / f"eval_{v}_s{seed}.npz", allow_pickle=False))
    cal_scores = L.calibration_trajectory_scores(us[0], sizes.alpha_trans)
    from unisafe_jax.data.trajectories import load_trajectories
    from unisafe_jax.filter import save_filter
    save_filter(out / "filter_unisafe", pipe.obj(wms[0]), us[0], pipe.obj(reaches["unisafe"][0]),  # load_filter(DIR)
                task={"env": "dubins", "failure": "obstacle"},
                data=load_trajectories(Path(datas[0]["dir"]) / "train"))

    summary = T.summarize(per_seed)
    value_slices(out / "value_slices.png", evals, title="Dubins obstacle: learned V vs ground truth (dashed)")
    uncertainty_heatmaps(out / "uncertainty_heatmaps.png", evals["unisafe"], eps_list[0])
    if cal_scores is not None:
        calibration_histogram(out / "calibration_histogram.png", cal_scores, eps_list[0])
    floor = L.monitor_floor(gt, sizes, "obstacle")
    md = markdown(summary, sizes, seeds, eps_list, floor, per_seed, uq_method)
    if value_eps is not None:
        md += ("\nUNISafe's value was trained with the threshold calibrated on imagined ID rollouts of the calibration "
               f"split (`--value-epsilon {value_epsilon}`): {', '.join(f'{e:.3f}' for e in value_eps)} per seed "
               + ("for the imagined transitions, the posterior ε̂ for each rollout's first (posterior) one "
                  if value_epsilon == "per_kind" else "")
               + f"(posterior ε̂ {', '.join(f'{e:.3f}' for e in eps_list)}, which the evaluation and the saved filter "
               "use).\n")
    results = ctx.finish({"uq_method": uq_method, "epsilon_hat": eps_list, "per_seed": per_seed, "summary": summary,
                          "monitor_floor": floor, "paper": _paper_numbers.OBSTACLE, "value_epsilon": value_epsilon,
                          "value_epsilon_per_seed": value_eps, "value_epsilon_reports": value_eps_reports}, md)
    return results


if __name__ == "__main__":
    main()
