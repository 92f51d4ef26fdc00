"""Dubins car with OOD failures only (paper Table 1 / appendix UQ table): which uncertainty finds
the never-visited bands |y| > 0.6?

    python -m experiments.dubins_ood_only --preset quick --out runs/dubins_ood_only

The data hold only safe trajectories that never enter the bands (their failure classifier sees no
failure), so every method must infer the failure set from the world model's uncertainty. Per
method: a calibrated threshold epsilon_hat on held-out ID trajectories, a DDQN on
``min(l_z, kappa (eps - u))`` in imagination, then TPR, TNR, FPR, recall, precision, F1, B.Acc of
sign(max_a Q) vs the bands ground truth over an (x, y, theta) grid, and the closed-loop safe rate
of pi_safe from GT-safe initial states. JRD is also run with eps_hat ± 0.3.

Methods: total (TotalUncertainty: variance of the means of a unit-variance ensemble),
max_aleatoric, density_z, density_za (spline flows), ensemble_rssm (K prior heads in the world
model), jrd (log |JRD|, as the authors' code scores it), jrd at eps ± 0.3, and jrd_floor
(log max(JRD, 1e-6)). The alpha = 2 JRD of Gaussians with unequal covariances is negative whenever
members disagree about their variances more than about their means; on trained Dubins ensembles
almost every transition is negative, so the floored log collapses to the floor and the calibrated
threshold with it (seen in the quick run), while |JRD| keeps that disagreement as uncertainty.
"""

from __future__ import annotations

import numpy as np

from experiments import _dubins_pipeline as P
from experiments import _dubins_loop as L
from experiments import _dubins_tables as T
from experiments import _paper_numbers
from experiments._plots_results import calibration_histogram, uncertainty_heatmaps, value_slices
from unisafe_jax.cli import base_parser, with_devices

# name -> (uncertainty method, UncertaintyConfig overrides, epsilon offset, stage-name tag of the overrides)
METHODS = {
    "total": ("total", {"unit_variance": True}, 0.0, "_unitvar"),
    "ensemble_rssm": ("ensemble_rssm", {}, 0.0, ""),
    "max_aleatoric": ("max_aleatoric", {}, 0.0, ""),
    "density_za": ("density_za", {}, 0.0, ""),
    "density_z": ("density_z", {}, 0.0, ""),
    "jrd": ("jrd_abs", {}, 0.0, ""),
    "jrd_floor": ("jrd", {}, 0.0, ""),
    "pairwise_cs": ("pairwise_cs", {}, 0.0, ""),
    "pairwise_cs_img": ("pairwise_cs", {"imagined_horizon": 15}, 0.0, "_img15"),
    "jrd_plus_0.3": ("jrd_abs", {}, +0.3, ""),
    "jrd_minus_0.3": ("jrd_abs", {}, -0.3, ""),
}
LABELS = {"total": "TotalUncertainty", "ensemble_rssm": "EnsembleRSSM", "max_aleatoric": "MaxAleatoric",
          "density_za": "DensityEst (z, a)", "density_z": "DensityEst (z)", "jrd": "JRD (ε̂)",
          "jrd_floor": "log max(JRD, 1e-6) (ε̂)",
          "pairwise_cs": "Pairwise Cauchy–Schwarz (ε̂, not in the paper)",
          "pairwise_cs_img": "Pairwise C–S, ensemble also on imagination (ε̂, not in the paper)", "jrd_plus_0.3": "JRD (ε̂ + 0.3)",
          "jrd_minus_0.3": "JRD (ε̂ − 0.3)"}
ENSEMBLE_HEADS = 10


def sources_lines(per_seed: dict) -> list[str]:
    """Where each method's misses lie (``error_sources`` of the evaluation), a line per method and seed."""
    lines = ["", "Where the misses lie (FPR = GT-unsafe states called safe, split into those inside the bands, "
             "which the OOD score must flag, and those outside them, which need foresight; *flagged*: every "
             "action's u above ε̂):", ""]
    for name, runs in per_seed.items():
        for r in runs:
            es = r.get("error_sources")
            if not es:
                continue
            ins, safe = es["inside"], es["safe"]
            flag = lambda d: f"{d['flagged']:.2f}" if "flagged" in d else "–"
            fv = r.get("permitted")
            verdict = (f"; the filter's permitted set (some action with Q ≥ 0 and u ≤ ε̂) as a monitor: B.Acc "
                       f"{fv['balanced_accuracy']:.3f}, FPR {fv['fpr']:.3f}, recall {fv['tpr']:.3f}" if fv else "")
            lines.append(f"- {LABELS.get(name, name)}, seed {r.get('seed')}: FPR {r['fpr']:.3f} = "
                         f"{es['fpr_inside']:.3f} inside + {es['fpr_outside']:.3f} outside; in-band states flagged "
                         f"{flag(ins)}, called safe {ins['called_safe']:.2f}; GT-unsafe outside called safe "
                         f"{es['outside']['called_safe']:.2f}; GT-safe states flagged {flag(safe)}"
                         + (f"; the score alone (unsafe iff flagged, no value; one step ahead): B.Acc "
                            f"{es['flag_monitor']['balanced_accuracy']:.3f}, FPR {es['flag_monitor']['fpr']:.3f}"
                            if "flag_monitor" in es else "") + verdict
                         + (f"; the value trained with the threshold calibrated on imagined ID rollouts, "
                            f"{r['value_epsilon']:.3f}"
                            + (" (imagined transitions; ε̂ for each rollout's first, posterior one)"
                               if r.get("value_epsilon_mode") == "per_kind" else "")
                            if r.get("value_epsilon") is not None else ""))
    return lines


def markdown(summary: dict, sizes, seeds, eps: dict, floor: dict, per_seed: dict | None = None) -> str:
    cols = [("fpr", "FPR ↓"), ("recall", "Recall ↑"), ("tnr", "TNR ↑"), ("precision", "Pre. ↑"),
            ("f1", "F1 ↑"), ("balanced_accuracy", "B.Acc. ↑"), ("safe_total", "Safe rate ↑"),
            ("fpr_min", "FPR min ↓"), ("balanced_accuracy_min", "B.Acc. min ↑")]
    lines = [f"# Dubins car, OOD failures only (|y| > 0.6) — preset `{sizes.stage_preset}`, seeds {list(seeds)}",
             "", f"Data: {sizes.num_expert} safe trajectories that never enter the bands, "
             f"{sizes.num_calibration} calibration; images {sizes.image_size}².", "",
             "| Method | " + " | ".join(c[1] for c in cols) + " | ε̂ (seed 0) | paper B.Acc. | paper FPR |",
             "|---|" + "---|" * (len(cols) + 3)]
    for name in summary:
        paper = _paper_numbers.OOD_ONLY.get(name, {})
        e = eps.get(name)
        lines.append(f"| {LABELS.get(name, name)} | " + " | ".join(T.fmt(summary[name], c[0], 3) for c in cols)
                     + f" | {'–' if e is None else f'{e:.3f}'} | {T.paper_fmt(paper.get('balanced_accuracy'))}"
                     f" | {T.paper_fmt(paper.get('fpr'))} |")
    lines += ["", "Positive = safe. Mean ± std over seeds. Paper: appendix table 'Performance comparison "
              "of different uncertainty quantification methods'.", "", T.floor_line(floor)]
    lines += sources_lines(per_seed or {})
    return "\n".join(lines) + "\n"


@with_devices
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {list(METHODS)}")
    p.add_argument("--progress", action="store_true")
    P.add_budget_args(p)
    P.add_data_args(p, random=False)
    L.add_value_epsilon_arg(p)
    args = p.parse_args(argv)
    sizes = P.sizes_from_args(args)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        p.error(f"unknown method(s) {unknown}; choose from {list(METHODS)}")
    run = L.start(p, args, sizes, "bands", "dubins_ood_only", variants=len(methods),
                  methods=len({(METHODS[m][0], tuple(sorted(METHODS[m][1].items()))) for m in methods}),
                  vmapped=False, world_models=args.seeds * (1 + ("ensemble_rssm" in methods)), challenging=False)
    out, seeds, pipe, gt_rec, gt = run.out, run.seeds, run.pipe, run.gt_rec, run.gt

    per_seed = {m: [] for m in methods}
    eps_first, evals, uq_info, cal_scores = {}, {}, {}, None
    shared = {}   # what the methods of one seed share in the evaluation (L.evaluate)
    for seed in seeds:
        data = pipe.dataset("ood_only", gt_rec, seed)
        wm = pipe.world_model(data, seed)
        wm_ens = pipe.world_model(data, seed, ensemble_heads=ENSEMBLE_HEADS) if "ensemble_rssm" in methods else None
        uqs, value_eps = {}, {}
        for name in methods:
            method, over, offset, tag = METHODS[name]
            base = wm_ens if method == "ensemble_rssm" else wm
            key = (method, tuple(sorted(over.items())))
            if key not in uqs:
                uqs[key] = pipe.uncertainty(base, data, method, seed, overrides=over, tag=tag)
            uq = uqs[key]
            u = pipe.obj(uq)
            if u.epsilon_hat is None:
                raise RuntimeError(f"{uq['dir']}: no finite conformal threshold")
            eps = float(u.epsilon_hat) + offset
            imagined = args.value_epsilon != "posterior"   # the value trains with the imagination-calibrated threshold
            if imagined and key not in value_eps:
                value_eps[key] = L.imagined_value_epsilon(pipe, base, data, u, sizes)
                P.log(f"[{name} seed {seed}] value threshold on imagined ID rollouts: {value_eps[key][0]:.3f} "
                      f"(posterior eps_hat {float(u.epsilon_hat):.3f})")
            if imagined:
                value_eps_of, over, eps_tag = L.value_epsilon_stage(args.value_epsilon, value_eps[key][0] + offset, eps)
            else:
                value_eps_of, over, eps_tag = (eps if offset else None), {}, ""   # None: eps_hat
            reach = pipe.reachability(base, data, "unisafe", seed, "bands", uq=uq, epsilon=value_eps_of,
                                      tag=tag + eps_tag + (f"_eps{offset:+.1f}" if offset else ""), **over)
            res = L.evaluate(out, f"{name}_s{seed}", gt, pipe.obj(base), pipe.obj(reach), "bands", sizes, seed,
                             uncertainty=u, epsilon=eps, challenging=False, shared=shared,
                             progress=pipe.progress)
            info = u.report
            res.update(seed=seed, auroc_ood=info.get("auroc_ood"), tpr_ood=info.get("tpr_ood"),
                       fpr_id=info.get("fpr_id"))
            if key in value_eps:
                res.update(value_epsilon=value_eps[key][0] + offset, value_epsilon_report=value_eps[key][1],
                           value_epsilon_mode=args.value_epsilon)
            per_seed[name].append(res)
            P.log(f"[{name} seed {seed}] eps {eps:.3f} B.Acc {res['balanced_accuracy']:.3f} "
                  f"FPR {res['fpr']:.3f} safe {res['safe_total']:.3f} AUROC_ood {info.get('auroc_ood')}")
            if seed == seeds[0]:
                eps_first[name] = eps
                uq_info[name] = {k: info.get(k) for k in ("auroc_ood", "tpr_ood", "fpr_id", "calibration")}
                uq_info[name]["epsilon_hat"] = u.epsilon_hat
                if name in ("jrd", "jrd_floor", "total", "density_za", "pairwise_cs"):
                    evals[name] = dict(np.load(out / f"eval_{name}_s{seed}.npz", allow_pickle=False))
                if name == "jrd":
                    cal_scores = L.calibration_trajectory_scores(u, sizes.alpha_trans)

    summary = T.summarize(per_seed)
    if evals:
        value_slices(out / "value_slices.png", evals, title="OOD-only bands: learned V vs ground truth (dashed)")
        first = "jrd" if "jrd" in evals else next(iter(evals))
        uncertainty_heatmaps(out / "uncertainty_heatmaps.png", evals[first], eps_first.get(first))
    if cal_scores is not None:
        calibration_histogram(out / "calibration_histogram.png", cal_scores, eps_first["jrd"])
    floor = L.monitor_floor(gt, sizes, "bands")
    return run.finish({"methods": methods, "epsilon_first_seed": eps_first, "uncertainty_first_seed": uq_info,
                       "per_seed": per_seed, "summary": summary, "monitor_floor": floor,
                       "value_epsilon": args.value_epsilon,
                       "paper": _paper_numbers.OOD_ONLY},
                      markdown(summary, sizes, seeds, eps_first, floor, per_seed))


if __name__ == "__main__":
    main()
