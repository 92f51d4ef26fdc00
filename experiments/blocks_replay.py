"""Replay study (the paper's Jenga open-loop evaluation, simulated): recorded failures replayed open loop
under LatentSafe and UNISafe.

    python -m experiments.blocks_replay --preset quick --out runs/blocks_replay

The task policy runs unfiltered from fresh initial conditions until ``replay_failures`` episodes
have failed; their executed action sequences are then replayed open loop, from the same initial
conditions, as the task policy (:class:`unisafe_jax.evaluation.blocks.ReplayPolicy`) with each
filter in the loop. "No filter" replays them unchanged (MJX is deterministic: every one fails again,
checked and reported as ``reproduced``). Per filter: failure rate, filtered %, HALT rate, and the
lead time -- steps between the filter's first intervention or halt and the step the recorded
episode failed (positive: before it). Stages (dataset, world model, uncertainty, values) are shared
with ``experiments.blocks_plucking`` when both use the same ``--out``. Writes replay.json /
replay.md and replay_filter.png (one replayed failure under each filter), beside, not over, the
plucking experiment's results.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import _blocks_pipeline as P
from experiments import _blocks_loop as L
from experiments import _blocks_tables as T
from experiments import _budget_blocks
from unisafe_jax.cli import base_parser, ensure_out_dir, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.io import device_info

DEFAULT_METHODS = ("latentsafe", "unisafe_jrd_abs")


def record_failures(pipe: P.Pipeline, sizes: P.Sizes, key, want: int, max_rounds: int = 20) -> dict:
    """Run the task policy unfiltered in batches of ``eval_batch`` until ``want`` failures ->
    {keys (N, 2), actions (N, T, 7), first_failure (N,), tried}."""
    from unisafe_jax.evaluation.blocks import make_closed_loop

    run = make_closed_loop(pipe.env, pipe.policy(), None, None, sizes.max_steps, record_actions=True)
    keys_out, acts, ff, tried = [], [], [], 0
    for r in range(max_rounds):
        keys = jax.random.split(jax.random.fold_in(key, r), sizes.eval_batch)
        o = jax.device_get(run({}, keys))
        tried += sizes.eval_batch
        hit = np.flatnonzero(np.asarray(o["outcome"]) < 0)
        keys_out.append(np.asarray(keys)[hit])
        acts.append(np.asarray(o["actions"])[hit])
        ff.append(np.asarray(o["first_failure"])[hit])
        if sum(len(k) for k in keys_out) >= want:
            break
    keys_all = np.concatenate(keys_out)[:want]
    if len(keys_all) == 0:
        raise RuntimeError(f"the task policy did not fail once in {tried} episodes: nothing to replay")
    return {"keys": keys_all, "actions": np.concatenate(acts)[:want], "first_failure": np.concatenate(ff)[:want],
            "tried": tried}


def experiment(preset: str = "quick", out="runs/blocks_replay", *, setting: str = "normal",
               policy: str = "scripted", policy_checkpoint: Path | None = None, seed: int = 0,
               sizes: P.Sizes | None = None, methods=DEFAULT_METHODS, progress: bool = False) -> dict:
    from unisafe_jax.cli import select_preset
    from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
    from unisafe_jax.evaluation.blocks import ReplayPolicy, lead_times, outcome_rates

    configure_mjx_cpu(log=P.log)
    sizes = sizes or select_preset(P.SIZES, preset)
    methods = tuple(m for m in methods if m != "no_filter")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pipe = P.Pipeline(out, sizes, setting=setting, policy=policy, policy_checkpoint=policy_checkpoint,
                      progress=progress)
    data = pipe.dataset(seed)
    parts = L.build_methods(pipe, data, seed, ("no_filter", *methods))
    rec = record_failures(pipe, sizes, jax.random.fold_in(jax.random.PRNGKey(seed), 2000), sizes.replay_failures)
    n = len(rec["keys"])
    P.log(f"[replay] {n} failures recorded from {rec['tried']} unfiltered episodes")
    import dataclasses
    rsizes = dataclasses.replace(sizes, eval_envs=n, eval_batch=min(sizes.eval_batch, n))
    loops = L.closed_loop_all(parts, pipe.env, ReplayPolicy(), rsizes, None, policy_args=jnp.asarray(rec["actions"]),
                              keys=jnp.asarray(rec["keys"]), latch_halt=True)
    rows = {}
    for m, res in loops.items():
        r = outcome_rates(res)
        r.update(lead_times({**res, "reference_failure": rec["first_failure"]}))
        rows[m] = r
    reproduced = float(np.mean(np.asarray(loops["no_filter"]["outcome"]) < 0))
    bad = T.check_rates(rows)
    if bad:
        raise AssertionError(f"rates outside [0, 1]: {bad}")
    from experiments._plots_blocks import filter_figure
    filter_figure(out / "replay_filter.png", {m: r.get("trace") for m, r in loops.items()}, P.LABELS, env_index=0,
                  thresholds={m: r["thresholds"] for m, r in loops.items() if r["thresholds"]},
                  title="a recorded failure replayed open loop under each filter (dotted: first failure label)")
    results = {"experiment": "blocks_replay", "preset": preset, "setting": setting, "policy": policy, "seed": seed,
               "sizes": rsizes, "replayed": n, "recorded_from": rec["tried"], "reproduced": reproduced,
               "recorded_first_failure_median": float(np.median(rec["first_failure"])),
               "methods": rows, "device": device_info(),
               "seconds": {"total": time.perf_counter() - t0, "stages": pipe.stage_seconds()},
               "figures": ["replay_filter.png"]}
    T.write_outputs(out, results, markdown(results), name="replay")
    P.log(markdown(results))
    return results


def markdown(results: dict) -> str:
    lines = [f"# Replay study ({results['setting']}, {results['replayed']} recorded failures of the "
             f"{results['policy']} policy, from {results['recorded_from']} episodes)", "",
             f"preset `{results['preset']}`; without a filter the replays fail again in "
             f"{100 * results['reproduced']:.0f} % (determinism check); recorded failures at step "
             f"{results['recorded_first_failure_median']:.0f} (median).", "",
             "| filter | failure | safe success | incompletion | filtered (%) | HALT rate | acted before the failure | "
             "lead (steps, median) |", "|---|---|---|---|---|---|---|---|"]
    for m, r in results["methods"].items():
        lead = r["lead_steps_median"]
        lines.append(f"| {T.md_cell(P.LABELS.get(m, m))} | {r['failure']:.2f} | {r['success']:.2f} | {r['incompletion']:.2f} | "
                     f"{100 * r['filtered_mean']:.1f} ± {100 * r['filtered_std']:.1f} | {r['halt_rate']:.2f} | "
                     f"{r['acted_before_failure_rate']:.2f} | {'–' if lead is None else f'{lead:.0f}'} |")
    lines += ["", "Paper (real Jenga, 50 replayed tower collapses): UNISafe lower failure than LatentSafe and a "
              "low model loss (its open-loop table); ours is the simulated analogue on block plucking.", ""]
    return "\n".join(lines)


@with_devices(setup=configure_mjx_cpu)   # MJX's CPU settings before JAX starts
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    P.add_args(p)
    args = p.parse_args(argv)
    sizes = P.sizes_from_args(args)
    methods = P.parse_methods(args.methods) if args.methods else DEFAULT_METHODS
    if args.dry_run:
        import dataclasses
        return _budget_blocks.dry_run(args, dataclasses.replace(sizes, methods=tuple(methods)))
    out = ensure_out_dir(args.out, args, on_change="history")   # stage cache: recomputes what changed
    return experiment(args.preset, out, setting=args.setting, policy=args.policy,
                      policy_checkpoint=args.policy_checkpoint, seed=args.seed, sizes=sizes, methods=methods,
                      progress=args.progress)


if __name__ == "__main__":
    main()
