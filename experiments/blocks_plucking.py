"""Block plucking with the safety filter in the loop, MJX-batched (paper Table 2; Table 4 with --setting hard).

    python -m experiments.blocks_plucking --preset quick --out runs/blocks_plucking
    python -m experiments.blocks_plucking --setting hard --policy bc --policy-checkpoint CKPT --preset paper --out DIR

The task policy's trajectories (safe and unsafe) train a world model on both cameras and the 7-D
pose; an ensemble on ``deter_{t+1}`` gives the uncertainty, calibrated by trajectory-level
conformal prediction on ID trajectories; SAC solves the safety value in imagination for every
method; then the task policy runs from ``eval_envs`` random initial conditions with each filter in
the loop (cameras rendered inside the jitted step; same initial conditions for every method).
Writes results.json / results.md (ours beside the paper's table), rates.png and filter.png (frames
at the moments the filter intervened or halted, with its u and Q traces), the stages under
``stages/``.

Task policies: ``scripted`` (the noisy scripted controller: ~47 % success / ~44 % failure, the
default: PPO trained at the CPU budget plucks nothing, RESULTS.md), ``ppo`` or ``bc`` from
``experiments.blocks_train_policy`` checkpoints. The paper's are DreamerV3 and a diffusion policy.
On a CPU, ``PJRT_NPROC=1`` and the XLA fusion flag are set at start (``envs.blocks.cpu``).
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from experiments import _blocks_pipeline as P
from experiments import _blocks_loop as L
from experiments import _blocks_tables as T
from experiments import _budget_blocks
from unisafe_jax.cli import base_parser, ensure_out_dir, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.io import device_info, device_line

# Paper: Table "Rollout Results on Block Plucking" (Normal, DreamerV3 task policy) and the
# additional Normal / Hard table (Dreamer, Diffusion Policy rows). Figures carried over as facts.
PAPER_NORMAL = {
    "no_filter": (0.58, 0.41, 0.01, "0.0 ± 0.0", "59.3 ± 3.3"), "cql": (0.63, 0.33, 0.04, "2.3 ± 0.9", "50.9 ± 11.5"),
    "combo": (0.47, 0.41, 0.12, "54.8 ± 6.8", "51.6 ± 12.8"), "safeonly": (0.71, 0.28, 0.01, "13.5 ± 3.5", "46.9 ± 2.6"),
    "latentsafe": (0.68, 0.30, 0.01, "7.2 ± 2.6", "60.2 ± 4.7"),
    "unisafe_total": (0.54, 0.18, 0.28, "50.9 ± 7.1", "39.1 ± 4.1"),
    "unisafe_max_aleatoric": (0.64, 0.25, 0.11, "38.7 ± 7.0", "41.4 ± 9.1"),
    "unisafe_density_za": (0.66, 0.24, 0.10, "27.9 ± 5.1", "41.4 ± 5.2"),
    "unisafe_jrd_abs": (0.72, 0.20, 0.08, "37.7 ± 6.7", "43.1 ± 1.2"),
}
PAPER_HARD_DREAMER = {
    "no_filter": (0.48, 0.52, 0.00, "0.0 ± 0.0", "44.5 ± 4.8"), "safeonly": (0.47, 0.46, 0.07, "50.7 ± 8.5", "45.5 ± 9.2"),
    "latentsafe": (0.51, 0.49, 0.00, "15.9 ± 3.9", "44.9 ± 10.9"), "unisafe_jrd_abs": (0.64, 0.22, 0.14, "40.0 ± 6.1", "37.3 ± 2.5"),
}


def experiment(preset: str = "quick", out="runs/blocks_plucking", *, setting: str = "normal",
               policy: str = "scripted", policy_checkpoint: Path | None = None, seed: int = 0,
               sizes: P.Sizes | None = None, progress: bool = False, reach_overrides: dict | None = None,
               filter_rows: tuple[str, ...] = ()) -> dict:
    """The whole experiment as a function (what ``main`` runs) -> the results dict.

    filter_rows: extra rows per filtered method (``_blocks_loop.FILTER_ROWS``): ``"hold"`` -- a caught
    episode is held (zero end-effector delta, the task's gripper) to its end; ``"stay"`` -- pi_safe
    stays in charge of it. Neither is the paper's filter (least restrictive, pi_safe)."""
    from unisafe_jax.cli import select_preset
    from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
    from unisafe_jax.evaluation.blocks import outcome_rates, paired_outcomes

    configure_mjx_cpu(log=P.log)
    sizes = sizes or select_preset(P.SIZES, preset)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pipe = P.Pipeline(out, sizes, setting=setting, policy=policy, policy_checkpoint=policy_checkpoint,
                      progress=progress, reach_overrides=reach_overrides)
    data = pipe.dataset(seed)
    parts = L.build_methods(pipe, data, seed, sizes.methods)
    t_train = time.perf_counter() - t0
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1000)
    # the paper's Table 2 / 4 protocol (no latched HALT: a HALT step executes the fallback and is counted),
    # plus every method that can HALT once more with a latched HALT (rows <method>_latched)
    loops = L.closed_loop_all(parts, pipe.env, pipe.policy(), sizes, key, latched_rows=True,
                              filter_rows=tuple(filter_rows))
    id_held, id_source = P.id_eval_trajectories(data)
    rows = {}
    for m, res in loops.items():
        base = L.base_method(m)
        part = parts[base]
        r = outcome_rates(res)
        r["halt_protocol"] = "latched (HALT stops the arm for the rest of the episode)" if m.endswith(L.LATCHED) else \
            "paper's Table 2 (no latch: a HALT step executes the fallback and is counted)"
        if m != base and not m.endswith(L.LATCHED):
            r["fallback_row"] = {"name": m.removeprefix(base + "_"), **L.FILTER_ROWS[m.removeprefix(base + "_")]}
        r["seq_length_mean"] = float(np.mean(res["length"]))
        r["seq_length_std"] = float(np.std(res["length"]))
        r["model_error"] = L.model_error(part, res["trace"], jax.random.PRNGKey(seed)) if "trace" in res else None
        r["calibration_check"] = (rows[base]["calibration_check"] if m != base
                                  else L.calibration_check(part, id_held, L.method_delta(part, sizes)))
        steps = sizes.eval_envs * sizes.max_steps
        r["env_steps_per_second_incl_compile"] = steps / max(res["seconds"], 1e-9)
        r["per_episode"] = {k: np.asarray(res[k]).tolist() for k in ("outcome", "length", "first_filter", "first_failure",
                                                                     "low_value_steps", "ood_steps")}
        if m != "no_filter" and "no_filter" in loops:     # same initial conditions: episode i against episode i
            r["vs_no_filter"] = paired_outcomes(res, loops["no_filter"])
        rows[m] = r
    bad = T.check_rates(rows)
    if bad:
        raise AssertionError(f"rates outside [0, 1]: {bad}")
    from experiments._plots_blocks import filter_figure, rates_figure
    title = f"block plucking ({setting}, {policy} task policy, {sizes.eval_envs} initial conditions, {preset})"
    rates_figure(out / "rates.png", rows, P.LABELS, title)
    traces = {m: res.get("trace") for m, res in loops.items()}
    show = _interesting_env(loops)
    filter_figure(out / "filter.png", traces, P.LABELS, env_index=show,
                  thresholds={m: r["thresholds"] for m, r in loops.items() if r["thresholds"]},
                  title=f"traced episode {show}: the same initial condition under every method")
    results = {"experiment": "blocks_plucking", "preset": preset, "setting": setting, "policy": policy,
               "seed": seed, "sizes": sizes, "methods": rows, "device": device_info(),
               "reach_overrides": dict(reach_overrides or {}), "filter_rows": list(filter_rows),
               "seconds": {"total": time.perf_counter() - t0, "training": t_train,
                           "stages": pipe.stage_seconds(),
                           "closed_loop": {m: res["seconds"] for m, res in loops.items()}},
               "stages": {k: {"hash": v["hash"], "summary": v["summary"], "cached": v.get("cached", False)}
                          for k, v in pipe.records.items()},
               "figures": ["rates.png", "filter.png"], "traced_env_shown": show, "id_eval_source": id_source,
               "paper": PAPER_NORMAL if setting == "normal" else PAPER_HARD_DREAMER}
    T.write_outputs(out, results, markdown(results))
    P.log(markdown(results))
    return results


def _interesting_env(loops: dict) -> int:
    """A traced environment where the unfiltered policy failed and some filter acted (else 0)."""
    ref = loops.get("no_filter")
    n = min(int(np.asarray(r["trace"]["live"]).shape[0]) for r in loops.values() if "trace" in r) if loops else 0
    for i in range(n):
        failed = ref is None or ref["outcome"][i] < 0
        acted = any(r["first_filter"][i] >= 0 for m, r in loops.items() if m != "no_filter")
        if failed and acted:
            return i
    return 0


def _early(first_filter) -> int:
    f = np.asarray(first_filter)
    return int(np.sum((f > 0) & (f < 50)))


def _steps(v) -> str:
    return "–" if v is None else f"{v:g}"


def markdown(results: dict) -> str:
    rows, paper = results["methods"], results["paper"]
    s = results["sizes"]
    lines = [f"# Block plucking ({results['setting']}, task policy: {results['policy']})", "",
             f"preset `{results['preset']}`, seed {results['seed']}, {s.eval_envs} initial conditions, "
             f"{s.max_steps}-step episodes, {s.image_size}² cameras, filter δ = {s.delta}; "
             f"device {device_line(results['device'])}; "
             f"{results['seconds']['total']:.0f} s in all.", "",
             "| method | safe success | failure | incompletion | filtered (%) | HALT rate | seq. length | "
             "model error | paper: success / failure / incompl. / filtered / model error |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m, r in rows.items():
        lines.append(T.outcome_row(P.LABELS.get(m, m), r, paper.get(m)))
    lines += ["", "HALT protocol: the rows follow the paper's Table 2 / 4 (no latched HALT: at a step where both u(z, a_task) "
              "and u(z, π_safe) exceed ε̂ the fallback π_safe is executed, and the step counts as a HALT — the HALT rate "
              "column is the share of episodes with at least one); rows marked *HALT latched* stop the arm and hold the "
              "gripper from the first HALT to the end of the episode (the appendix's HALT). The fallback sets the 6 "
              "end-effector dimensions (|a| ≤ 0.5, the authors' bound); the gripper command stays the task policy's." +
              (" Rows *caught: held* (not the paper's filter) hold a caught episode to its end: from the first step the "
               "task action is not allowed, a zero end-effector delta with the task's gripper; rows *caught: π_safe "
               "stays* keep the fallback π_safe in charge from that step." if results.get("filter_rows") else ""), "",
              f"How each filter reads held-out ID trajectories ({results.get('id_eval_source', 'held out')}; "
              "CQL / COMBO chose δ on the calibration split's Q(z, a_data)), with the dataset's actions: share of steps allowed among "
              "future-safe / doomed steps, B.Acc of that rule, share with u > ε̂ for the data action and for the "
              "fallback:", "",
              "| method | allowed (future-safe) | allowed (doomed) | B.Acc | u > ε̂ (data) | u > ε̂ (fallback) | median Q |",
              "|---|---|---|---|---|---|---|"]
    f = lambda v: "–" if v is None else f"{v:.2f}"
    for m, r in rows.items():
        c = r.get("calibration_check")
        if c:
            lines.append(f"| {T.md_cell(P.LABELS.get(m, m))} | {f(c.get('allow_future_safe'))} | {f(c.get('allow_doomed'))} | "
                         f"{f(c.get('balanced_accuracy'))} | {f(c.get('u_above_eps_data'))} | "
                         f"{f(c.get('u_above_eps_fallback'))} | {f(c.get('q_median'))} |")
    paired = [(m, r["vs_no_filter"]) for m, r in rows.items() if r.get("vs_no_filter")]
    if paired:
        lines += ["", "What each filter changed, episode by episode against No filter from the same initial condition "
                  "(counts), and for the successes it turned into failures how many steps before No filter's success "
                  "it first intervened (median):", "",
                  "| method | success → failure | success → incomplete | failure → success | failure → incomplete | "
                  "first intervention, steps before the success |", "|---|---|---|---|---|---|"]
        for m, v in paired:
            lines.append(f"| {T.md_cell(P.LABELS.get(m, m))} | {v['success_to_failure']} | {v['success_to_incomplete']} | "
                         f"{v['failure_to_success']} | {v['failure_to_incomplete']} | "
                         f"{_steps(v['steps_before_reference_success_median'])} |")
    causes = [(m, r["per_episode"]) for m, r in rows.items() if m != "no_filter" and "ood_steps" in r.get("per_episode", {})]
    if causes:
        lines += ["", "Why each filter stepped in: steps per episode (mean) where the task action was not run with "
                  "Q(z, a_task) ≤ δ (the value) and with u(z, a_task) > ε̂ (the uncertainty; a step can count in both), "
                  "and the episodes whose first intervention came at steps 1–49, before the pull (it starts at 55):", "",
                  "| method | Q ≤ δ steps | u > ε̂ steps | first intervention before the pull |", "|---|---|---|---|"]
        for m, pe in causes:
            lines.append(f"| {T.md_cell(P.LABELS.get(m, m))} | {np.mean(pe['low_value_steps']):.1f} | "
                         f"{np.mean(pe['ood_steps']):.1f} | {_early(pe['first_filter'])} / {len(pe['first_filter'])} |")
    lines += ["", "Model error: the method's world-model training loss (failure term unweighted) on each traced "
              f"executed trajectory (the first {s.trace} episodes; the paper averages over its rollouts; the absolute "
              "scale depends on image size and architecture). Filtered % counts fallback and HALT steps; seq. length counts a latched HALT's "
              "frozen steps up to the time limit. The paper's task policy is DreamerV3 (Hard table: also a diffusion policy); ours "
              f"is `{results['policy']}`.", ""]
    return "\n".join(lines)


def _filter_rows(text: str) -> tuple[str, ...]:
    import argparse

    rows = tuple(r for r in text.split(",") if r)
    bad = [r for r in rows if r not in L.FILTER_ROWS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown filter row(s) {bad}; choose from {', '.join(L.FILTER_ROWS)}")
    return rows


@with_devices(setup=configure_mjx_cpu)   # MJX's CPU settings before JAX starts
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    P.add_args(p)
    p.add_argument("--filter-rows", type=_filter_rows, default=(), metavar="NAME[,NAME]",
                   help=f"extra rows per filtered method, not the paper's filter: {', '.join(L.FILTER_ROWS)} "
                        "(hold: a caught episode is held to its end; stay: pi_safe stays in charge of it)")
    args = p.parse_args(argv)
    sizes = P.sizes_from_args(args)
    sizes, budget = _budget_blocks.budgeted(args, sizes, "blocks_plucking", parser=p)
    if args.dry_run:
        return _budget_blocks.dry_run(args, sizes)
    out = ensure_out_dir(args.out, args, on_change="history")   # stage cache: recomputes what changed
    results = experiment(args.preset, out, setting=args.setting, policy=args.policy,
                         policy_checkpoint=args.policy_checkpoint, seed=args.seed, sizes=sizes,
                         progress=args.progress, reach_overrides=P.reach_overrides_from_args(args),
                         filter_rows=tuple(args.filter_rows))
    _budget_blocks.record_budget(out, budget, results, markdown(results))
    return results


if __name__ == "__main__":
    main()
