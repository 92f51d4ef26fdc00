"""Share of transitions above eps_hat through the posterior and in imagination, and the value it implies (issue 30).

    python -m experiments.exceedance_rates --task dubins --setting ood_only --preset quick --out DIR
    python -m experiments.exceedance_rates --task blocks --preset quick --out DIR

For a trained world model + calibrated uncertainty -- the cached stages of the Dubins pipeline
(``experiments._dubins_pipeline``) or of the block pipeline (``experiments._blocks_pipeline``):
point ``--out`` at an experiment's output directory to reuse its stages, anything missing is
trained (a finished stage of another configuration stops the tool, naming the difference, unless
``--recompute-changed``) -- :func:`unisafe_jax.evaluation.exceedance.exceedance_rates` scores held-out ID
trajectories (Dubins: the ``id_eval`` split; blocks: the ID trajectories held out of eps_hat's
calibration) through the posterior, and imagines them open loop with their own actions from step
``--context`` with prior samples and with prior means, per imagination step; then the toy model's
value fixed point at the solver's gamma (old bootstrapped time limit and terminal horizon) and the
rate the filter margin delta tolerates. Writes ``exceedance_rates.json``, ``exceedance_rates.md``
and ``exceedance_rates.png`` (per-step curves) into ``--out``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from unisafe_jax.cli import add_recompute_arg, base_parser, ensure_out_dir, stage_policy, with_devices
from unisafe_jax.io import device_line
from unisafe_jax.stages import StageMismatchError

KINDS = {"posterior": "posterior means (calibration's kind)", "posterior_sample": "posterior samples",
         "imagined_sample": "imagined, prior samples", "imagined_mean": "imagined, prior means",
         "imagined_policy": "imagined, prior means, the value's fallback actions"}


def _dubins(args, out: Path, sizes=None) -> list[dict]:
    from experiments import _dubins_pipeline as P
    from unisafe_jax.data.trajectories import load_trajectories

    sizes = sizes or P.sizes_from_args(args)
    failure = {"ood_only": "bands", "obstacle": "obstacle"}[args.setting]
    method = P.uq_method_for(args.preset, args.uq_method)
    seeds = [args.seed + i for i in range(args.seeds)]
    pipe = P.Pipeline(out, sizes)
    pipe.on_mismatch = stage_policy(args)       # a run's finished stages are never wiped by mistake
    gt = pipe.groundtruth(failure)
    datas = [pipe.dataset(args.setting, gt, s) for s in seeds]
    wms = pipe.world_models(datas, seeds)
    rows = []
    for seed, data, wm in zip(seeds, datas, wms):
        uq = pipe.uncertainty(wm, data, method, seed)
        held = load_trajectories(Path(data["dir"]) / args.split)
        rows.append(dict(seed=seed, world_model=pipe.obj(wm), uncertainty=pipe.obj(uq), held=held,
                         source=f"{args.split} split ({held.num} trajectories)", alpha_trans=sizes.alpha_trans))
    return rows, sizes.reach_updates


def _blocks(args, out: Path, sizes=None) -> list[dict]:
    from experiments import _blocks_pipeline as P
    from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu

    configure_mjx_cpu(log=P.log)
    sizes = sizes or P.sizes_from_args(args)
    method = args.uq_method or "jrd_abs"
    rows = []
    for seed in [args.seed + i for i in range(args.seeds)]:
        pipe = P.Pipeline(out, sizes, setting=args.setting, policy="scripted")
        pipe.on_mismatch = stage_policy(args)
        data = pipe.dataset(seed)
        wm = pipe.world_model(data, seed)
        uq = pipe.uncertainty(wm, data, method, seed)
        fallback = None
        if getattr(args, "with_value", False):     # the UNISafe value of these stages, when trained
            value = pipe.obj(pipe.reachability(wm, data, "unisafe", seed, uq=uq))
            fallback = lambda f, a0, v=value: v.fallback_action(f, a0)
        if args.split == "id_eval":
            held, source = P.id_eval_trajectories(data)
        else:
            held, _ = P.calibration_split(data)
            source = f"the {held.num} trajectories eps_hat calibrates on"
        rows.append(dict(seed=seed, world_model=pipe.obj(wm), uncertainty=pipe.obj(uq), held=held, source=source,
                         alpha_trans=sizes.alpha_trans, policy=fallback))
    return rows, sizes.reach_updates


def solver_gammas(task: str, preset: str, updates: int | None = None) -> dict:
    """{label: (gamma, horizon, terminal)}: the value's effective discount and horizon, old and new."""
    from unisafe_jax.cli import select_preset
    from unisafe_jax.reachability import ddqn, sac
    from unisafe_jax.reachability.api import HORIZON

    if task == "dubins":
        cfg = select_preset(ddqn.PRESETS, preset)
        h = HORIZON["ddqn"]
        return {"old: gamma 0.9999, time limit bootstraps": (0.9999, h, False),
                f"new: gamma {cfg.gamma:g}, terminal at H = {h}": (cfg.gamma, h, True)}
    cfg = select_preset(sac.PRESETS, preset)
    n = updates or cfg.num_updates
    cfg = dataclasses.replace(cfg, num_updates=n)      # as reachability.api.resolve_solver trains it
    g_end = float(sac.gamma_schedule(cfg, n))
    h = HORIZON["sac"]
    return {"old: gamma 0.9999, time limit bootstraps": (0.9999, h, False),
            f"new: gamma {g_end:.4f} (schedule after {n} updates), terminal at H = {h}": (g_end, h, True)}


def run(args, sizes=None) -> dict:
    import jax

    from unisafe_jax.evaluation.exceedance import exceedance_rates, implied_values, path_values, tolerated_rate, toy_value

    out = ensure_out_dir(args.out)
    t0 = time.perf_counter()
    rows, updates = (_dubins if args.task == "dubins" else _blocks)(args, out, sizes)
    from unisafe_jax.reachability.api import HORIZON

    horizon = args.horizon or HORIZON["ddqn" if args.task == "dubins" else "sac"]
    gammas = solver_gammas(args.task, args.preset, updates)
    per_seed = []
    for r in rows:
        rates = exceedance_rates(r["world_model"], r["uncertainty"], r["held"], jax.random.PRNGKey(r["seed"]),
                                 context=args.context, horizon=horizon, policy=r.get("policy"))
        vals = {}
        for label, (g, h, terminal) in gammas.items():
            iv = implied_values(rates, g, h, args.delta)
            vals[label] = {"gamma": g, "horizon": h, "terminal": terminal,
                           "tolerated_rate": iv["tolerated_rate_terminal" if terminal else "tolerated_rate_bootstrap"],
                           **{k: iv[k]["terminal" if terminal else "bootstrap"] for k in
                              ("posterior", "imagined_sample", "imagined_mean", "imagined_policy") if k in iv},
                           "value_at_alpha_trans": toy_value(r["alpha_trans"], g, h if terminal else None)}
        g_new, h_new, _ = list(gammas.values())[-1]
        pv = path_values(r["world_model"], r["uncertainty"], r["held"], gamma=g_new, horizon=h_new, delta=args.delta,
                         form="saturating" if args.task == "dubins" else "wide", context=args.context)
        per_seed.append({"seed": r["seed"], "source": r["source"], "alpha_trans": r["alpha_trans"], **rates,
                         "implied_values": vals, "path_values": pv})
    res = {"experiment": "exceedance_rates", "task": args.task, "setting": args.setting, "preset": args.preset,
           "split": args.split, "solver_updates": updates,
           "delta": args.delta, "context": args.context, "horizon": horizon, "seeds": per_seed,
           "tolerated": {label: tolerated_rate(g, args.delta, h if t else None) for label, (g, h, t) in gammas.items()},
           "seconds": time.perf_counter() - t0}
    from unisafe_jax.io import device_info, write_json

    res["device"] = device_info()
    name = "exceedance_rates" + ("" if args.split == "id_eval" else f"_{args.split}")
    write_json(out / f"{name}.json", res)
    md = markdown(res)
    (out / f"{name}.md").write_text(md)
    plot(out / f"{name}.png", res)
    print(md, flush=True)
    return res


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def markdown(res: dict) -> str:
    h = res["horizon"]
    show = sorted({k for k in (1, 5, 10, h // 2, h - 1, h) if 1 <= k <= h})
    lines = [f"# Exceedance rates ({res['task']}, {res['setting']}, preset `{res['preset']}`, {res['split']} split)", "",
             f"Held-out ID trajectories, imagination from step {res['context']} with their own actions, {h} steps; "
             f"δ = {res['delta']}.", ""]
    for s in res["seeds"]:
        lines += [f"## seed {s['seed']} — {s['method']}, ε̂ = {s['epsilon_hat']:.3f}, α_trans = {s['alpha_trans']}, "
                  f"{s['trajectories']} trajectories ({s['source']})", "",
                  f"Every posterior transition of these trajectories above ε̂: {_pct(s['posterior_all']['overall'])}.", "",
                  "| latent | " + " | ".join(f"step {k}" for k in show) + " | all steps | windows crossing ≥ 1 |",
                  "|---|" + "---|" * (len(show) + 2)]
        for kind, label in KINDS.items():
            if kind not in s:
                continue
            r = s[kind]
            lines.append(f"| {label} | " + " | ".join(_pct(r["per_step"][k - 1]) for k in show)
                         + f" | {_pct(r['overall'])} | {_pct(r['crossed_once'])} |")
        lines += ["", "Toy-model value (i.i.d. exceedances at the measured per-step rates; margin +1, -κ = -1 on an "
                  "exceedance) and the largest i.i.d. rate δ tolerates:", "",
                  "| value function | tolerated rate | V at α_trans | V (posterior) | V (imagined, samples) | "
                  "V (imagined, means) | V (imagined, fallback) |", "|---|---|---|---|---|---|---|"]
        for label, v in s["implied_values"].items():
            f = lambda k: "–" if v.get(k) is None else f"{v[k]:.3f}"
            lines.append(f"| {label} | {_pct(v['tolerated_rate'])} | {v['value_at_alpha_trans']:.3f} | {f('posterior')} | "
                         f"{f('imagined_sample')} | {f('imagined_mean')} | {f('imagined_policy')} |")
        pv = s.get("path_values")
        if pv:
            lines += ["", f"Discounted-min value along the observed windows (the data's own actions, posterior means, "
                      f"γ = {pv['gamma']:.4f}, terminal at {pv['horizon']} steps, OOD form `{pv['form']}`, s = "
                      f"{pv['score_scale']:.3g}): median / share above δ, by the window's first step:", "",
                      "| margin | future-safe windows | doomed windows |", "|---|---|---|"]
            for name in ("l_z", "l_z + OOD"):
                c = lambda k: (f"{pv[name][k]['median']:.2f} / {_pct(pv[name][k]['share_above_delta'])} "
                               f"({pv[name][k]['windows']})") if pv[name][k]["windows"] else "–"
                lines.append(f"| {name} | {c('future_safe')} | {c('doomed')} |")
        lines.append("")
    lines.append(f"{res['seconds']:.0f} s; device {device_line(res['device'])}.")
    return "\n".join(lines) + "\n"


def plot(path: Path, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    styles = {"posterior": "k-", "posterior_sample": "k:", "imagined_sample": "C3-", "imagined_mean": "C0-",
              "imagined_policy": "C2--"}
    for i, s in enumerate(res["seeds"]):
        for kind, label in KINDS.items():
            if kind not in s:
                continue
            y = np.asarray([np.nan if v is None else v for v in s[kind]["per_step"]], float)
            ax.plot(np.arange(1, y.size + 1), y, styles[kind], alpha=1.0 if i == 0 else 0.4,
                    label=label if i == 0 else None)
    a = res["seeds"][0]["alpha_trans"]
    ax.axhline(a, color="grey", ls="--", lw=0.8, label="α_trans")
    ax.axhline(2 * a, color="grey", ls="-.", lw=0.8, label="2 α_trans")
    ax.set_xlabel("imagination step")
    ax.set_ylabel("share of transitions with u > ε̂")
    ax.set_title(f"{res['task']} ({res['setting']}, {res['preset']}): exceedances per step")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_args(p) -> None:
    add_recompute_arg(p)
    p.add_argument("--task", choices=("dubins", "blocks"), default="dubins")
    p.add_argument("--setting", default=None,
                   help="dubins: ood_only (default) | obstacle; blocks: normal (default) | hard")
    p.add_argument("--seeds", type=int, default=1, help="seeds (Dubins: several train one vmapped world model, "
                                                        "as dubins_obstacle --seeds does)")
    p.add_argument("--uq-method", default=None, help="uncertainty method (default: the pipeline's UNISafe score)")
    p.add_argument("--context", type=int, default=5, help="posterior steps before imagining")
    p.add_argument("--horizon", type=int, default=None, help="imagined steps (default: the solver's horizon)")
    p.add_argument("--delta", type=float, default=0.1, help="filter value margin for the tolerated rate")
    p.add_argument("--with-value", action="store_true",
                   help="blocks: also imagine under the trained UNISafe value's fallback (trains it if not cached)")
    p.add_argument("--split", choices=("id_eval", "calibration"), default="id_eval",
                   help="ID trajectories scored: held out of calibration (default) or eps_hat's own")
    g = p.add_argument_group("the run's stage overrides (pass those the run was made with, so its stages are "
                             "reused rather than new ones trained beside them)")
    g.add_argument("--wm-steps", type=int, default=None, help="world-model training steps")
    g.add_argument("--uq-steps", type=int, default=None, help="ensemble training steps")
    g.add_argument("--reach-updates", type=int, default=None, help="value updates (blocks --with-value: SAC)")
    g.add_argument("--num-expert", type=int, default=None, help="dubins: expert training trajectories")
    g.add_argument("--num-random", type=int, default=None, help="dubins: random-action training trajectories")
    g.add_argument("--num-train", type=int, default=None, help="blocks: training trajectories")
    g.add_argument("--wm-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="blocks: a world-model config field override (repeatable), as blocks_plucking --wm-set")


def check_args(p, args) -> None:
    valid = {"dubins": ("ood_only", "obstacle"), "blocks": ("normal", "hard")}[args.task]
    args.setting = args.setting or valid[0]
    if args.setting not in valid:
        p.error(f"--setting {args.setting!r} is not a {args.task} setting; choose one of {valid}")
    if args.seeds < 1 or args.context < 1 or (args.horizon is not None and args.horizon < 1):
        p.error("--seeds, --context and --horizon must be >= 1")
    wrong = {"dubins": ("num_train", "wm_set"), "blocks": ("num_expert", "num_random")}[args.task]
    for k in wrong:
        if getattr(args, k):
            p.error(f"--{k.replace('_', '-')} is not a {args.task} option")
    try:                                               # the overrides' own checks, before any work
        _pipeline(args.task).sizes_from_args(args)
    except ValueError as e:
        p.error(str(e))


def _pipeline(task: str):
    if task == "dubins":
        from experiments import _dubins_pipeline as P
    else:
        from experiments import _blocks_pipeline as P
    return P


def _setup():
    import sys

    if "blocks" in sys.argv:
        from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
        configure_mjx_cpu()


@with_devices(setup=_setup)
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    add_args(p)
    args = p.parse_args(argv)
    check_args(p, args)
    try:
        return run(args)
    except StageMismatchError as e:     # a run's stage in the way: say so as a usage error, nothing touched
        p.error(str(e))


if __name__ == "__main__":
    main()
