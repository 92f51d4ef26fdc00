"""A Dubins experiment's run and evaluation wiring: its start (output directory, stage cache,
ground truth; ``--dry-run`` / ``--time-budget``: :func:`start`, :func:`start_run`), the evaluation of
each value function (monitor classification on the evaluation grid and closed-loop safe rates:
:func:`evaluate`; the grid's floor :func:`monitor_floor`; the calibration split's per-trajectory
scores :func:`calibration_trajectory_scores`), and its finish (:meth:`Run.finish`: results.json /
results.md).

The stages are :mod:`experiments._dubins_pipeline`; the tables :mod:`experiments._dubins_tables`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments._dubins_pipeline import Pipeline, Sizes, log
from experiments._dubins_tables import write_outputs


@dataclasses.dataclass
class Run:
    out: Path
    seeds: list[int]
    pipe: Pipeline
    gt_rec: dict
    gt: Any
    t_start: float
    experiment: str = ""
    preset: str = ""
    budget: dict | None = None        # --time-budget: {"key", "plan", "estimate"} (experiments._plan)

    def finish(self, fields: dict, md: str) -> dict:
        """results.json = the shared keys (experiment, preset, seeds, sizes, stage / total seconds,
        device) + ``fields``; results.md = ``md`` (also printed). Returns the results dict. A budgeted
        run adds ``time_budget`` (the plan) and a departure line to results.md."""
        from unisafe_jax.io import device_info

        results = {"experiment": self.experiment, "preset": self.preset, "seeds": self.seeds,
                   "sizes": self.pipe.sizes, **fields, "stage_seconds": self.pipe.stage_seconds(),
                   "total_seconds": time.perf_counter() - self.t_start, "device": device_info()}
        if self.budget is not None:
            from experiments._plan import departure_line

            results["time_budget"] = {**self.budget["plan"], "estimate": self.budget["estimate"]}
            md = md.rstrip("\n") + "\n\n" + departure_line(self.budget["plan"], BUDGET_LABELS) + "\n"
        write_outputs(self.out, results, md)
        print(md)
        return results


BUDGET_LABELS = {"world_model": "world model", "uncertainty": "ensemble / flow", "reachability": "DDQN"}
# --time-budget keeps these stages at their preset length while it cuts the others, when that costs them at
# most a quarter of their length (experiments._plan.plan_budget's keep_full: why, there).
KEEP_WHOLE = ("uncertainty",)


def start(parser, args, sizes: Sizes, failure: str, experiment: str, variants: int = 2, methods: int = 1,
          **estimate_kw) -> Run:
    """Shared CLI start of every Dubins experiment: checks the seeds, answers ``--dry-run`` (the
    estimated wall-clock of ``variants`` value functions and ``methods`` uncertainty methods per seed,
    then exit), then :func:`start_run`. ``--time-budget``: the ground truth first, then the plan
    (:func:`experiments._plan.budget_plan`; ``estimate_kw``: how the experiment runs its stages, see
    :func:`experiments._budget.estimate`) whose training lengths the pipeline then trains."""
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    over = {"time_limit": args.time_limit} if getattr(args, "time_limit", None) else None
    if getattr(args, "time_budget", None) is not None:
        from experiments._plan import BudgetError

        try:
            return _start_budgeted(args, sizes, failure, experiment, variants, methods, estimate_kw, over)
        except BudgetError as e:
            parser.error(str(e))
    if getattr(args, "dry_run", False):
        from experiments import _budget

        est = _budget.estimate(sizes, args.seeds, variants=variants, methods=methods, **estimate_kw)
        print(_budget.table(est), flush=True)
        raise SystemExit(0)
    return start_run(sizes, args.out, [args.seed + i for i in range(args.seeds)], failure, experiment,
                     progress=args.progress, reach_overrides=over)


def budget_key(experiment: str, sizes: Sizes, seeds, variants: int, methods: int, estimate_kw: dict) -> dict:
    """What the measured rates of a budgeted run depend on (experiments._plan.budget_plan's ``key``)."""
    return {"experiment": experiment, "preset": sizes.stage_preset, "seeds": [int(x) for x in seeds],
            "sizes": dataclasses.asdict(sizes), "variants": variants, "methods": methods, "estimate": estimate_kw,
            "device": str(jax.devices()[0])}


def _start_budgeted(args, sizes: Sizes, failure: str, experiment: str, variants: int, methods: int,
                    estimate_kw: dict, reach_overrides: dict | None = None) -> Run:
    from experiments import _budget, _plan

    t0 = time.perf_counter()
    seeds = [args.seed + i for i in range(args.seeds)]
    run = start_run(sizes, args.out, seeds, failure, experiment, progress=args.progress,
                    reach_overrides=reach_overrides)
    setting = "ood_only" if failure == "bands" else "obstacle"
    key = budget_key(experiment, sizes, seeds, variants, methods, estimate_kw)
    probe = lambda: _budget.estimate(sizes, len(seeds), variants, methods, setting=setting, gt=run.gt, **estimate_kw)
    rec = _plan.budget_plan(run.out, key, args.time_budget, probe, log=log, started=t0, keep_full=KEEP_WHOLE)
    print(_budget.table(rec["estimate"], "plots and disk writes"), flush=True)
    print(_plan.plan_table(rec["plan"]), flush=True)
    if getattr(args, "dry_run", False):
        raise SystemExit(0)
    run.pipe.sizes = _plan.scaled_sizes(sizes, rec["plan"])
    run.budget = rec
    return run


def start_run(sizes: Sizes, out, seeds, failure: str, experiment: str, progress: bool = False,
              reach_overrides: dict | None = None) -> Run:
    """The Python-API start of a Dubins experiment: output directory, stage cache, ground truth."""
    from unisafe_jax.cli import claim_out_dir, ensure_out_dir

    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("start_run: at least one seed is needed")
    out = ensure_out_dir(out)   # locked, provenance recorded; the stage cache recomputes what changed
    claim_out_dir(out, {"sizes": sizes, "seeds": seeds, "failure": failure}, f"experiments.{experiment}", "history")
    t_start = time.perf_counter()
    pipe = Pipeline(out, sizes, progress=progress, reach_overrides=reach_overrides)
    gt_rec = pipe.groundtruth(failure)
    return Run(out, seeds, pipe, gt_rec, pipe.obj(gt_rec), t_start, experiment, sizes.stage_preset)


def calibration_trajectory_scores(uncertainty, alpha_trans: float) -> np.ndarray | None:
    """Per-trajectory conformal scores of the calibration split (for the histogram)."""
    from unisafe_jax.uncertainty import trajectory_scores

    a = uncertainty.arrays
    if "calibration_scores" not in a:
        return None
    idx = a.get("cal_idx", np.arange(len(a["calibration_lengths"])))
    return trajectory_scores(a["calibration_scores"][idx], a["calibration_lengths"][idx], alpha_trans)


VALUE_EPSILONS = ("posterior", "imagined", "per_kind")   # the threshold(s) UNISafe's value trains with (--value-epsilon)


def add_value_epsilon_arg(parser) -> None:
    parser.add_argument("--value-epsilon", choices=VALUE_EPSILONS, default="posterior",
                        help="the threshold UNISafe's value is trained with: the posterior eps_hat (the paper's, "
                             "default), one calibrated on imagined ID rollouts of the calibration split "
                             "(imagined; unisafe_jax.uncertainty.imagined_calibration), or per_kind: each latent kind "
                             "against its own kind's threshold -- eps_hat for a rollout's first transition, scored at "
                             "its posterior start, the imagined one for the imagined transitions "
                             "(ReachabilityConfig.start_epsilon). The evaluation and the runtime filter keep eps_hat")


def value_epsilon_stage(value_epsilon: str, imagined_eps: float | None, eps_hat: float) -> tuple[float | None, dict, str]:
    """What UNISafe's DDQN stage gets for ``--value-epsilon``: (epsilon or None for eps_hat, config overrides,
    stage tag)."""
    if value_epsilon not in VALUE_EPSILONS:
        raise ValueError(f"unknown value_epsilon {value_epsilon!r}; choose one of {VALUE_EPSILONS}")
    if value_epsilon == "posterior":
        return None, {}, ""
    if imagined_eps is None:
        raise ValueError(f"value_epsilon {value_epsilon!r} needs the imagination-calibrated threshold")
    if value_epsilon == "imagined":
        return float(imagined_eps), {}, "_epsimg"
    return float(imagined_eps), {"start_epsilon": float(eps_hat)}, "_epskind"


def imagined_value_epsilon(pipe, wm: dict, data: dict, uncertainty, sizes: Sizes) -> tuple[float, dict]:
    """The threshold calibrated on imagined ID rollouts of ``data``'s calibration split, and its report
    (:func:`unisafe_jax.uncertainty.imagined_calibration.calibrate_on_imagination`)."""
    from unisafe_jax.data.trajectories import load_trajectories
    from unisafe_jax.uncertainty.imagined_calibration import calibrate_on_imagination

    cal = load_trajectories(Path(data["dir"]) / "calibration")
    return calibrate_on_imagination(pipe.obj(wm), uncertainty, cal, sizes.alpha_trans, sizes.alpha_cal)


# --- evaluation --------------------------------------------------------------------------------

@functools.lru_cache(maxsize=16)
def _q_fn(q_cfg, num_actions: int):
    from unisafe_jax.reachability import ddqn

    return lambda p, feat: ddqn.q_values(p, q_cfg, num_actions, feat)


class _Memo:
    """``memo(key, owners, make)``: ``make()`` once per (key, identity of each owner) in the ``shared``
    dict (none: always). The entry holds its owners, so their ids stay theirs while it lives; objects
    made from other owners (another world model, say) get entries of their own instead of evicting."""

    def __init__(self, shared: dict | None):
        self.shared = shared

    def __call__(self, key, owners: tuple, make):
        if self.shared is None:
            return make()
        full = (key, tuple(id(o) for o in owners))
        if full not in self.shared:
            self.shared[full] = (owners, make())
        return self.shared[full][1]


def evaluate(out: Path, name: str, gt, world_model, value, failure: str, sizes: Sizes, seed: int,
             uncertainty=None, epsilon: float | None = None, challenging: bool = True,
             rollouts: bool = True, shared: dict | None = None, progress: bool = False) -> dict:
    """Monitor classification on the evaluation grid (sign of max_a Q, and of min(l_z, max_a Q))
    + closed-loop safe rates from GT-safe and challenging starts, and where the loop's own choice of
    action doomed a savable car (``wrong_choice_*``: the share of rollouts; ``wrong_choice``: every figure
    of :func:`unisafe_jax.evaluation.dubins.choice_errors`);
    saves ``eval_<name>.npz``.

    ``permitted``: the runtime filter's permitted set scored as a monitor, max_a min(Q, eps - u) >= 0 with the
    posterior eps (delta = 0; LatentSafe's filter checks no u: max_a Q); ``error_sources``: where the misses
    lie (both in :mod:`unisafe_jax.evaluation.dubins`).

    ``shared``: a dict kept across the calls of one experiment; what does not depend on the value
    (the grid's posterior latents, l_z and u, V_gt, the initial states) is then computed once per
    (ground truth, world model, uncertainty, seed) and reused -- both methods of a seed evaluate on
    the same latents and starts (they do without it too: the keys derive from the seed). Logs the
    monitor's figures before the rollouts start; ``progress``: a bar over the rollout chunks."""
    from unisafe_jax.envs import dubins
    from unisafe_jax.evaluation import dubins as ev
    from unisafe_jax.reachability.conservative import VARIANTS
    from unisafe_jax.world_model import get_feat

    wm_params, wm_config = world_model.params, world_model.config
    q_fn = _q_fn(value.solver_config, value.num_actions)   # one function per config: compiled once
    q_params = value.params
    key = jax.random.PRNGKey(1000 + seed)
    t0 = time.perf_counter()
    memo = _Memo(shared)
    parts = {}    # seconds of each part of the monitor computed in this call (a shared part reused: absent)

    def timed(part, make):
        def run():
            t = time.perf_counter()
            out = jax.block_until_ready(make())
            parts[part] = time.perf_counter() - t
            return out
        return run

    states = ev.evaluation_states(sizes.eval_xy, sizes.eval_theta)
    grid = (sizes.eval_xy, sizes.eval_theta, sizes.image_size, failure, seed)
    feat = memo(("feat", grid), (world_model,), timed("grid_latents", lambda: get_feat(ev.encode_states(
        wm_params, wm_config, jnp.asarray(states), key, failure=failure, image_size=sizes.image_size))))
    q = np.asarray(timed("q", lambda: jax.jit(q_fn)(q_params, feat))())
    v = q.max(-1)
    lz = memo(("lz", grid), (world_model,), timed("l_z", lambda: np.asarray(jax.jit(world_model.failure_margin)(feat))))
    gt_v = memo(("gt_v", grid), (gt,), timed("v_gt", lambda: np.asarray(gt.value(jnp.asarray(states)))))
    metrics = ev.score_monitor(v, gt_v)
    metrics_min = ev.score_monitor(np.minimum(v, lz), gt_v)   # min(l_z, max_a Q): no one-step floor
    per_theta = []
    n_xy = sizes.eval_xy * sizes.eval_xy
    for i in range(sizes.eval_theta):
        sl = slice(i * n_xy, (i + 1) * n_xy)
        m = ev.score_monitor(v[sl], gt_v[sl])
        per_theta.append({"theta": float(states[sl][0, 2]), "balanced_accuracy": m["balanced_accuracy"],
                          "fpr": m["fpr"]})
    u = None
    if uncertainty is not None:
        u = memo(("u", grid), (world_model, uncertainty),
                 timed("u", lambda: np.asarray(uncertainty.score_all_actions(feat, np.eye(3, dtype=np.float32)))))
    variant = VARIANTS.get(getattr(value, "variant", None))
    if variant is None:
        raise ValueError(f"evaluate: the value's variant {getattr(value, 'variant', None)!r} is not one of "
                         f"{sorted(VARIANTS)}: cannot tell whether its filter checks u")
    u_eps = (u, epsilon) if u is not None and epsilon is not None else (None, None)
    filter_u_eps = u_eps if variant.use_ood else (None, None)     # LatentSafe's filter checks no u
    permitted = ev.score_monitor(ev.permitted_value(q, *filter_u_eps), gt_v)
    true_margin = memo(("margin", grid), (), lambda: np.asarray(dubins.margin_fn(failure)(jnp.asarray(states))))
    sources = ev.error_sources(v, gt_v, true_margin, learned_margin=lz, uncertainty=u_eps[0], epsilon=u_eps[1])
    t_mon = time.perf_counter() - t0
    log(f"[{name}] monitor on {states.shape[0]} grid states: B.Acc {metrics['balanced_accuracy']:.3f} "
        f"FPR {metrics['fpr']:.3f} = {sources['fpr_inside']:.3f} inside the failure set + {sources['fpr_outside']:.3f} "
        f"outside ({t_mon:.1f} s: " + ", ".join(f"{k} {x:.1f}" for k, x in parts.items()) + ")")

    t0 = time.perf_counter()
    k1, k2, k3, k4 = jax.random.split(jax.random.fold_in(key, 7), 4)
    roll_total = {"safe_rate": float("nan"), "num": 0, "trajectories": None}
    if rollouts:
        s_total = memo(("starts", sizes.rollouts_total, seed), (gt,), lambda: ev.initial_states(gt, sizes.rollouts_total, k1))
        roll_total = ev.closed_loop(q_fn, q_params, wm_params, wm_config, s_total, k2, failure=failure,
                                    image_size=sizes.image_size, steps=sizes.rollout_steps, progress=progress,
                                    desc=f"{name} rollouts")
    roll_ch = {"safe_rate": float("nan"), "num": 0}
    if rollouts and challenging:
        s_ch = memo(("challenging", sizes.rollouts_challenging, seed), (gt,),
                    lambda: ev.initial_states(gt, sizes.rollouts_challenging, k3, challenging=True))
        roll_ch = ev.closed_loop(q_fn, q_params, wm_params, wm_config, s_ch, k4, failure=failure,
                                 image_size=sizes.image_size, steps=sizes.rollout_steps, progress=progress,
                                 desc=f"{name} challenging")
    judge = lambda s0, r: ev.choice_errors(gt, s0, r["trajectories"], r["actions"], r["live"], r["safe"])
    wrong_total = judge(s_total, roll_total) if roll_total["num"] else None
    wrong_ch = judge(s_ch, roll_ch) if roll_ch["num"] else None
    t_roll = time.perf_counter() - t0
    if rollouts:
        log(f"[{name}] closed loop: safe {roll_total['safe_rate']:.3f} of {roll_total['num']}, challenging "
            f"{roll_ch['safe_rate']:.3f} of {roll_ch['num']} ({t_roll:.1f} s)")
    np.savez_compressed(Path(out) / f"eval_{name}.npz", states=states, value=v, q=q, margin=lz, gt_value=gt_v,
                        uncertainty=u if u is not None else np.zeros((0,)),
                        rollout_states=roll_total["trajectories"][:64] if roll_total["trajectories"] is not None
                        else np.zeros((0,)))
    res = {**{k: metrics[k] for k in ("tpr", "tnr", "fpr", "recall", "precision", "f1", "balanced_accuracy",
                                     "accuracy")},
           "with_margin": {k: metrics_min[k] for k in ("tpr", "tnr", "fpr", "precision", "f1",
                                                       "balanced_accuracy")},
           **{f"{k}_min": metrics_min[k] for k in ("fpr", "precision", "balanced_accuracy", "recall", "tnr")},
           "per_theta": per_theta, "error_sources": sources,
           "permitted": {k: permitted[k] for k in ("tpr", "tnr", "fpr", "precision", "f1", "balanced_accuracy")},
           "safe_total": roll_total["safe_rate"], "num_total": roll_total["num"],
           "safe_challenging": roll_ch["safe_rate"], "num_challenging": roll_ch["num"],
           "wrong_choice_total": wrong_total["rate"] if wrong_total else float("nan"),
           "wrong_choice_challenging": wrong_ch["rate"] if wrong_ch else float("nan"),
           "wrong_choice": {"total": wrong_total, "challenging": wrong_ch},
           "epsilon": epsilon, "monitor_seconds": t_mon, "monitor_parts_seconds": parts, "rollout_seconds": t_roll,
           "eval_states": int(states.shape[0])}
    return res


def monitor_floor(gt, sizes: Sizes, failure: str) -> dict:
    """FPR / B.Acc a perfect Q scores on the evaluation grid under each monitor definition
    (``max_q``: the paper's max_a Q; ``min_margin``: min(l, max_a Q)), and the no-foresight reference
    (``failure_set``: unsafe only inside the true failure set); see evaluation.dubins."""
    from unisafe_jax.evaluation import dubins as ev

    fl = ev.monitor_floor(gt, ev.evaluation_states(sizes.eval_xy, sizes.eval_theta), failure)
    return {k: {m: v[m] for m in ("tpr", "tnr", "fpr", "precision", "f1", "balanced_accuracy")} for k, v in fl.items()}
