"""What a block-plucking experiment will cost on this device, measured before it starts
(``python -m experiments.blocks_plucking --dry-run``; the Dubins counterpart is ``_budget``).

:func:`estimate` builds the stages' real configurations from the preset's :class:`Sizes` (budget
overrides applied), times a few steps of each on random data or a random model of the right shapes
(compilation measured separately) and extrapolates to the planned counts: data collection (the MJX
rollout with both cameras, in batches of ``collect_batch``), the world model, the ensemble, SAC per
method that trains one, and the closed loops' simulator part. Estimates, not promises: the filter's
own cost inside the closed loop (encoder, ensemble, critic per step) is not probed -- measure it with
``benchmarks.bench_blocks_filter`` -- and neither are encoding, calibration and plots.

The block launchers' ``--dry-run`` (:func:`dry_run`) and ``--time-budget`` (:func:`budgeted`,
:func:`record_budget`) live here too.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments._blocks_pipeline import Sizes, log
from experiments._blocks_tables import write_outputs
from experiments._budget import _timed

PROBE_STEPS = 4   # control steps of the probe rollout


def _row(steps: int, first: float, per: float, per_steps: int, note: str) -> dict:
    compile_s = max(0.0, first - per)
    return {"steps": int(steps), "compile_s": compile_s, "step_s": per / per_steps,
            "seconds": compile_s + steps * per / per_steps, "note": note}


def collection_rate(sizes, setting: str = "normal", policy: str = "scripted", checkpoint=None) -> dict:
    """Seconds of the dataset rollouts: ``collect_batch`` environments with cameras, batch after batch."""
    from experiments._blocks_pipeline import make_env, task_policy
    from unisafe_jax.envs.blocks.rollout import make_rollout

    env = make_env(sizes, setting)
    roll = make_rollout(env, task_policy(policy, env, checkpoint), num_steps=PROBE_STEPS)
    keys = jax.random.split(jax.random.PRNGKey(0), sizes.collect_batch)
    first, per = _timed(lambda: roll(keys))
    num_safe = sizes.num_safe if "safeonly" in sizes.methods else 0
    # the success-only split keeps drawing batches until it has num_safe successes (about half succeed)
    batches = sum(math.ceil(n / sizes.collect_batch) for n in (sizes.num_train, sizes.num_calibration)) + \
        math.ceil(2 * num_safe / sizes.collect_batch)
    steps = batches * sizes.max_steps
    return _row(steps, first, per, PROBE_STEPS, f"{batches} batches of {sizes.collect_batch} envs x "
                f"{sizes.max_steps} steps (step = one batched control step)")


def _block_trajectories(n: int, t: int, size: int):
    from unisafe_jax.data.trajectories import Trajectories

    rng = np.random.default_rng(0)
    img = lambda: rng.integers(0, 256, (n, t, size, size, 3), dtype=np.uint8)
    return Trajectories(obs={"front": img(), "wrist": img(), "ee_pose": rng.normal(size=(n, t, 7)).astype(np.float32)},
                        action=rng.uniform(-1, 1, (n, t, 7)).astype(np.float32),
                        label=np.where(rng.random((n, t)) < 0.1, -1, 1).astype(np.int8),
                        state=np.zeros((n, t, 1), np.float32), is_first=np.arange(t)[None].repeat(n, 0) == 0,
                        is_last=np.arange(t)[None].repeat(n, 0) == t - 1, length=np.full(n, t, np.int32))


def _world_model_configs(sizes):
    import dataclasses

    from experiments._blocks_pipeline import _obs_spec
    from unisafe_jax.world_model import train_preset, world_model_preset

    config = world_model_preset(sizes.wm_preset, _obs_spec(sizes.image_size), 7, **dict(sizes.wm_overrides))
    tcfg = train_preset(sizes.wm_preset, **({"steps": sizes.wm_steps} if sizes.wm_steps is not None else {}),
                        **({"batch_size": sizes.wm_batch} if sizes.wm_batch is not None else {}))
    if sizes.stage_preset == "smoke":
        tcfg = dataclasses.replace(tcfg, seq_len=min(tcfg.seq_len, 8))
    return config, tcfg


def world_model_rate(sizes) -> dict:
    from unisafe_jax.world_model import init_train_state, make_train_chunk, sampler
    from unisafe_jax.world_model.model import failure_class_weights

    config, tcfg = _world_model_configs(sizes)
    traj = _block_trajectories(4, tcfg.seq_len + 4, sizes.image_size)
    data, starts = sampler.device_dataset(config, traj), sampler.valid_starts(traj.length)
    w = jnp.asarray(failure_class_weights(config, traj.label))
    chunk = 2
    fn = make_train_chunk(config, tcfg, chunk)
    box = {"s": init_train_state(config, tcfg, jax.random.PRNGKey(0))}

    def run():
        box["s"], m = fn(box["s"], data, starts, w)
        return m
    first, per = _timed(run)
    return {**_row(tcfg.steps, first, per, chunk, f"batch {tcfg.batch_size} x {tcfg.seq_len}"), "quantum": tcfg.chunk}


def ensemble_rate(sizes) -> dict:
    from unisafe_jax.uncertainty import uncertainty_preset
    from unisafe_jax.uncertainty.ensemble import (
        EnsembleConfig,
        EnsembleTrainState,
        _optimizer,
        _train_chunk,
        data_norm,
        init_ensemble,
    )
    from unisafe_jax.world_model import feat_dim

    config, _ = _world_model_configs(sizes)
    u = uncertainty_preset(sizes.stage_preset, steps=sizes.uq_steps)
    d_in, d_out = feat_dim(config) + 7, config.deter
    cfg = EnsembleConfig(num_members=u.num_members or 5, d_in=d_in, d_out=d_out, hidden_mults=u.hidden_mults,
                         batch_size=u.batch_size)
    x = np.random.default_rng(0).normal(size=(4096, d_in)).astype(np.float32)
    y = np.random.default_rng(1).normal(size=(4096, d_out)).astype(np.float32)
    params = init_ensemble(cfg, jax.random.PRNGKey(0), data_norm(x, y))
    box = {"s": EnsembleTrainState(step=jnp.zeros((), jnp.int32), params=params,
                                   opt_state=_optimizer(cfg).init(params.members), key=jax.random.PRNGKey(1))}
    chunk = 10

    def run():
        box["s"], loss = _train_chunk(cfg, box["s"], (jnp.asarray(x), jnp.asarray(y), None, jnp.int32(len(x))), chunk)
        return loss
    first, per = _timed(run)
    return {**_row(u.steps, first, per, chunk, f"K = {cfg.num_members}, batch {cfg.batch_size}"),
            "quantum": u.chunk_steps}


def sac_rate(sizes) -> dict:
    """SAC in a random world model of the preset's sizes with a K = 5 ensemble (UNISafe's margin)."""
    from unisafe_jax.reachability import api as R
    from unisafe_jax.reachability import sac
    from unisafe_jax.reachability.imagination import StartPool
    from unisafe_jax.uncertainty import Uncertainty
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig, init_ensemble
    from unisafe_jax.world_model import WorldModel, init_world_model, stoch_dim

    wcfg, _ = _world_model_configs(sizes)
    wm = WorldModel(wcfg, init_world_model(wcfg, jax.random.PRNGKey(0)))
    ecfg = EnsembleConfig(num_members=5, d_in=stoch_dim(wcfg) + wcfg.deter + 7, d_out=wcfg.deter)
    u = Uncertainty("jrd_abs", init_ensemble(ecfg, jax.random.PRNGKey(1)), ecfg, epsilon_hat=0.0)
    n = 256
    pool = StartPool(stoch=jnp.zeros((n, stoch_dim(wcfg))), deter=jnp.zeros((n, wcfg.deter)), priv=None)
    config = R.ReachabilityConfig(variant="unisafe", solver="sac", preset=sizes.stage_preset,
                                  updates=sizes.reach_updates)
    _, sc = R.resolve_solver(config, False, 7)
    env, _ = R.make_env(config, wm, u, pool, False)
    chunk = 10
    box = {"s": sac.sac_init(sc, env, jax.random.PRNGKey(2))}

    def run():
        box["s"], m = sac.sac_train_chunk(sc, env, box["s"], chunk)
        return m
    first, per = _timed(run)
    return {**_row(sc.num_updates, first, per, chunk, f"{sc.num_envs} imagined rollouts, batch {sc.batch_size}"),
            "quantum": sc.chunk_updates}


def estimate(sizes, setting: str = "normal", policy: str = "scripted", checkpoint=None) -> dict:
    """Per-stage seconds of a block experiment on this device (see the module docstring)."""
    from experiments._blocks_pipeline import METHODS

    t0 = time.perf_counter()
    methods = [m for m in sizes.methods if m in METHODS]
    trained = [m for m in methods if m != "no_filter"]
    col = collection_rate(sizes, setting, policy, checkpoint)
    wm = world_model_rate(sizes)
    ens = ensemble_rate(sizes)
    sa = sac_rate(sizes)
    n_wm = 1 + ("safeonly" in methods)
    loops = math.ceil(sizes.eval_envs / sizes.eval_batch) * sizes.max_steps
    per_loop = col["step_s"] * sizes.eval_batch / sizes.collect_batch   # env part scales with the batch
    n_ens = 1 + sum(m.startswith("unisafe_total") for m in methods) + ("safeonly" in methods)
    # fixed_s: what does not shrink with the training lengths (experiments._plan); trains: False for work
    # whose size the time budget leaves alone (data collection, closed loops)
    rows = {
        "data": {**col, "trains": False, "fixed_s": col["seconds"]},
        "world_model": {**wm, "seconds": n_wm * wm["seconds"], "fixed_s": n_wm * wm["compile_s"],
                        "note": wm["note"] + (", twice (SafeOnly's own)" if n_wm > 1 else "")},
        "uncertainty": {**ens, "seconds": ens["seconds"] * n_ens, "fixed_s": n_ens * ens["compile_s"],
                        "note": ens["note"] + "; one ensemble scored per method"},
        "reachability": {**sa, "seconds": sa["compile_s"] + len(trained) * (sa["seconds"] - sa["compile_s"]),
                         "fixed_s": sa["compile_s"], "note": sa["note"] + f"; {len(trained)} method(s)"},
        "closed_loop": {"steps": loops, "compile_s": col["compile_s"], "step_s": per_loop, "trains": False,
                        "seconds": len(methods) * (col["compile_s"] + loops * per_loop),
                        "note": f"{len(methods)} method(s) x {sizes.eval_envs} envs, simulator only"},
    }
    rows["closed_loop"]["fixed_s"] = rows["closed_loop"]["seconds"]
    rows["total"] = {"seconds": sum(r["seconds"] for r in rows.values())}
    return {"device": str(jax.devices()[0]), "rows": rows, "probe_seconds": time.perf_counter() - t0}


def table(est: dict) -> str:
    from experiments import _budget

    return _budget.table(est, "encoding, calibration, plots and the filter's own cost in the closed loop")


# --- the command line: --dry-run, --time-budget ------------------------------------------------------

def dry_run(args, sizes) -> dict:
    """``--dry-run``: time a few steps of every stage at the run's sizes, print the estimate, write
    nothing. Returns the estimate."""
    est = estimate(sizes, args.setting, args.policy, args.policy_checkpoint)
    print(table(est), flush=True)
    return est


BUDGET_LABELS = {"world_model": "world model", "uncertainty": "ensemble", "reachability": "SAC"}


def budgeted(args, sizes: Sizes, experiment: str, probe_sizes: Sizes | None = None, extra_sac_runs: int = 0,
             parser=None):
    """``--time-budget``: (scaled sizes, plan record) from the measured rates
    (:func:`experiments._plan.budget_plan`, the plan kept in ``--out``); ``--dry-run`` prints the plan
    and exits. Without a budget: (sizes, None). ``probe_sizes``: the sizes the probe times (default
    ``sizes``); ``extra_sac_runs``: SAC-sized trainings the probe's method list does not hold (the
    LOMPO task policies), added to the reachability row. A budget too small: ``parser.error``."""
    if getattr(args, "time_budget", None) is None:
        return sizes, None
    import time

    from experiments import _plan
    from unisafe_jax.cli import ensure_out_dir

    t0 = time.perf_counter()
    out = ensure_out_dir(args.out)
    key = {"experiment": experiment, "preset": sizes.stage_preset, "seed": args.seed, "setting": args.setting,
           "policy": args.policy, "sizes": dataclasses.asdict(sizes), "device": str(jax.devices()[0])}
    def probe():
        est = estimate(probe_sizes or sizes, args.setting, args.policy, args.policy_checkpoint)
        r = est["rows"]["reachability"]
        if extra_sac_runs:
            r["seconds"] += extra_sac_runs * r["steps"] * r["step_s"]
            r["note"] += f" + {extra_sac_runs} task-policy run(s)"
        est["rows"]["total"] = {"seconds": sum(v["seconds"] for k, v in est["rows"].items() if k != "total")}
        return est
    try:
        rec = _plan.budget_plan(out, key, args.time_budget, probe, log=log, started=t0)
    except _plan.BudgetError as e:
        if parser is None:
            raise
        parser.error(str(e))
    print(table(rec["estimate"]), flush=True)
    print(_plan.plan_table(rec["plan"]), flush=True)
    if args.dry_run:
        raise SystemExit(0)
    return _plan.scaled_sizes(sizes, rec["plan"]), rec


def record_budget(out: Path, rec: dict | None, results: dict, md: str, name: str = "results") -> None:
    """A budgeted run: ``time_budget`` (the plan) in results.json and its departure line in results.md."""
    if rec is None:
        return
    from experiments._plan import departure_line

    results["time_budget"] = {**rec["plan"], "estimate": rec["estimate"]}
    write_outputs(out, results, md.rstrip("\n") + "\n\n" + departure_line(rec["plan"], BUDGET_LABELS) + "\n", name)


__all__ = ["estimate", "table", "dry_run", "budgeted", "record_budget"]
