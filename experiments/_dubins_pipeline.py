"""The Dubins pipeline shared by the three Dubins experiments, as cached stages.

ground truth -> dataset -> world model -> uncertainty (+ calibration) -> reachability -> evaluation

Every stage runs the project's own launchable module (``experiments.dubins_groundtruth``,
``experiments.dubins_dataset``, ``experiments.train_world_model``, ``experiments.train_uncertainty``,
``experiments.train_reachability``) inside :func:`unisafe_jax.stages.run_stage`, so a stage whose
configuration (including the hashes of the stages it reads) is unchanged is reused from ``--out``
and anything else is recomputed. Evaluation (:mod:`unisafe_jax.evaluation.dubins`) encodes every
state through the world model as the authors do and compares sign(max_a Q) with the grid value.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import time
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.io import read_json, write_json
from unisafe_jax.stages import run_stage

PRESET_NAMES = ("smoke", "quick", "paper")

# UNISafe's uncertainty: log |JRD| (the authors' code takes the absolute value before the log). The
# alpha = 2 JRD is negative where members disagree about variances; log max(JRD, floor) then collapses
# to the floor (quick obstacle run: every calibration transition did, eps_hat = log 1e-6).
JRD_METHOD = "jrd_abs"
# UNISafe's uncertainty choices for the obstacle / ablation experiments: the paper's (authors') log |JRD|,
# or the members' pairwise Cauchy-Schwarz divergence (JRD's cross terms without its log K ceiling).
UQ_METHODS = (JRD_METHOD, "pairwise_cs")


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Sizes of one pipeline preset (sub-stage presets are passed to the stage modules)."""

    stage_preset: str            # preset handed to every stage module
    gt_grid: int                 # ground-truth grid points per axis
    num_expert: int
    num_random: int
    num_calibration: int
    image_size: int
    wm_steps: int | None         # None: the world-model preset's steps
    uq_steps: int | None
    reach_updates: int | None
    render_starts: int           # start pool of rendered random states for imagination
    eval_xy: int                 # evaluation grid points per axis in [-1, 1]^2
    eval_theta: int              # evaluation theta slices
    rollouts_total: int          # closed-loop GT-safe initial states
    rollouts_challenging: int
    rollout_steps: int
    alpha_cal: float = 0.05
    alpha_trans: float = 0.05
    num_ood_eval: int | None = None


SIZES = {
    "smoke": Sizes("smoke", gt_grid=17, num_expert=6, num_random=2, num_calibration=8, image_size=64,
                   wm_steps=20, uq_steps=20, reach_updates=100, render_starts=64, eval_xy=9, eval_theta=2,
                   rollouts_total=8, rollouts_challenging=4, rollout_steps=10, alpha_cal=0.25,
                   alpha_trans=0.1, num_ood_eval=4),
    "quick": Sizes("quick", gt_grid=51, num_expert=100, num_random=10, num_calibration=50, image_size=64,
                   wm_steps=1000, uq_steps=1000, reach_updates=8000, render_starts=2000, eval_xy=31,
                   eval_theta=8, rollouts_total=200, rollouts_challenging=50, rollout_steps=60,
                   num_ood_eval=50),
    "paper": Sizes("paper", gt_grid=51, num_expert=1000, num_random=50, num_calibration=500, image_size=128,
                   wm_steps=None, uq_steps=None, reach_updates=None, render_starts=20000, eval_xy=51,
                   eval_theta=8, rollouts_total=10000, rollouts_challenging=500, rollout_steps=100,
                   num_ood_eval=500),
}


def add_budget_args(parser) -> None:
    """Optional overrides of a preset's training lengths (recorded in results.json as ``sizes``)."""
    g = parser.add_argument_group("training budget (overrides the preset; default: the preset's)")
    g.add_argument("--wm-steps", type=int, default=None, help="world-model training steps")
    g.add_argument("--uq-steps", type=int, default=None, help="ensemble / flow training steps")
    g.add_argument("--reach-updates", type=int, default=None, help="DDQN updates")


def add_uq_method_arg(parser) -> None:
    parser.add_argument("--uq-method", choices=UQ_METHODS, default=JRD_METHOD,
                        help="UNISafe's uncertainty: jrd_abs (the paper's log |JRD|) or pairwise_cs")


def sizes_from_args(args) -> Sizes:
    """The preset's :class:`Sizes` with the budget overrides of :func:`add_budget_args` applied."""
    from unisafe_jax.cli import select_preset

    sizes = select_preset(SIZES, args.preset)
    over = {k: getattr(args, k) for k in ("wm_steps", "uq_steps", "reach_updates")
            if getattr(args, k, None) is not None}
    for k, v in over.items():
        if v < 1:
            raise ValueError(f"--{k.replace('_', '-')} must be >= 1, got {v}")
    return dataclasses.replace(sizes, **over) if over else sizes


def log(msg: str) -> None:
    print(msg, flush=True)


def call_module(module: str, argv: Sequence[str]) -> Any:
    """Run ``python -m module argv`` in this process (so compiled functions are shared)."""
    log(f"  $ python -m {module} {' '.join(map(str, argv))}")
    return importlib.import_module(module).main([str(a) for a in argv])


class Pipeline:
    """Cached Dubins stages under ``out``; each method returns the stage record."""

    def __init__(self, out: Path, sizes: Sizes, progress: bool = False):
        self.out = Path(out)
        self.sizes = sizes
        self.progress = progress
        self.records: dict[str, dict] = {}

    def _stage(self, name: str, config: dict, fn) -> dict:
        rec = run_stage(self.out / "stages", name, config, fn, log=log)
        self.records[name] = rec
        return rec

    def _np(self) -> list[str]:
        return [] if self.progress else ["--no-progress"]

    def groundtruth(self, failure: str) -> dict:
        s = self.sizes
        cfg = {"failure": failure, "grid": s.gt_grid, "preset": s.stage_preset}
        return self._stage(f"groundtruth_{failure}", cfg, lambda d: call_module(
            "experiments.dubins_groundtruth",
            ["--failure", failure, "--grid", s.gt_grid, "--preset", s.stage_preset, "--out", d]) or {})

    def dataset(self, setting: str, gt: dict, seed: int, num_expert: int | None = None,
                num_random: int | None = None) -> dict:
        s = self.sizes
        ne = s.num_expert if num_expert is None else num_expert
        nr = (0 if setting == "ood_only" else s.num_random) if num_random is None else num_random
        cfg = {"setting": setting, "gt": gt["hash"], "seed": seed, "num_expert": ne, "num_random": nr,
               "num_calibration": s.num_calibration, "image_size": s.image_size, "preset": s.stage_preset,
               "num_ood_eval": s.num_ood_eval}
        argv = ["--setting", setting, "--gt", Path(gt["dir"]) / "groundtruth.npz", "--num-expert", ne,
                "--num-random", nr, "--num-calibration", s.num_calibration, "--image-size", s.image_size,
                "--preset", s.stage_preset, "--seed", seed]
        if setting == "ood_only" and s.num_ood_eval:
            argv += ["--num-ood-eval", s.num_ood_eval]

        def fn(d):
            call_module("experiments.dubins_dataset", argv + ["--out", d])
            return read_json(Path(d) / "dataset.json")
        return self._stage(f"dataset_{setting}_r{nr}_s{seed}", cfg, fn)

    def world_model(self, data: dict, seed: int, ensemble_heads: int = 0) -> dict:
        s = self.sizes
        cfg = {"data": data["hash"], "seed": seed, "preset": s.stage_preset, "steps": s.wm_steps,
               "ensemble_heads": ensemble_heads, "eval_split": "auto"}  # auto: stratified train hold-out
        argv = ["--data", data["dir"], "--preset", s.stage_preset, "--seed", seed] + self._np()
        if s.wm_steps is not None:
            argv += ["--steps", s.wm_steps]
        if ensemble_heads:
            argv += ["--ensemble-heads", ensemble_heads]
        tag = f"_ens{ensemble_heads}" if ensemble_heads else ""

        def fn(d):
            res = call_module("experiments.train_world_model", argv + ["--out", d])
            return {k: res[k] for k in ("failure_accuracy", "failure_balanced_accuracy", "recon_mse",
                                        "train_steps", "steps_per_second")}
        return self._stage(f"world_model{tag}_{Path(data['dir']).name}", cfg, fn)

    def uncertainty(self, wm: dict, data: dict, method: str, seed: int, extra: Sequence[str] = (),
                    tag: str = "") -> dict:
        s = self.sizes
        cfg = {"wm": wm["hash"], "data": data["hash"], "method": method, "seed": seed,
               "preset": s.stage_preset, "steps": s.uq_steps, "alpha_cal": s.alpha_cal,
               "alpha_trans": s.alpha_trans, "extra": list(extra)}
        argv = ["--world-model", wm["dir"], "--data", data["dir"], "--method", method,
                "--preset", s.stage_preset, "--seed", seed, "--alpha-cal", s.alpha_cal,
                "--alpha-trans", s.alpha_trans] + list(extra) + self._np()
        if s.uq_steps is not None:
            argv += ["--steps", s.uq_steps]

        def fn(d):
            call_module("experiments.train_uncertainty", argv + ["--out", d])
            res = read_json(Path(d) / "uncertainty.json")
            return {k: res.get(k) for k in ("epsilon_hat", "auroc_ood", "tpr_ood", "fpr_id")}
        return self._stage(f"uncertainty_{method}{tag}_{Path(wm['dir']).name}", cfg, fn)

    def reachability(self, wm: dict, data: dict, variant: str, seed: int, failure: str,
                     uq: dict | None = None, method: str = JRD_METHOD, epsilon: float | None = None,
                     tag: str = "") -> dict:
        s = self.sizes
        cfg = {"wm": wm["hash"], "data": data["hash"], "uq": uq["hash"] if uq else None, "variant": variant,
               "method": method if uq else None, "epsilon": epsilon, "seed": seed, "preset": s.stage_preset,
               "updates": s.reach_updates, "render_starts": s.render_starts, "failure": failure}
        argv = ["--world-model", wm["dir"], "--data", Path(data["dir"]) / "train", "--variant", variant,
                "--method", method, "--preset", s.stage_preset, "--seed", seed, "--privileged-box",
                "--render-starts", s.render_starts, "--failure", failure] + self._np()
        if uq is not None:
            argv += ["--uncertainty", uq["dir"]]
        if epsilon is not None:
            argv += ["--epsilon", epsilon]
        if s.reach_updates is not None:
            argv += ["--updates", s.reach_updates]

        def fn(d):
            res = call_module("experiments.train_reachability", argv + ["--out", d])
            return {k: res.get(k) for k in ("updates", "updates_per_second", "imagined_transitions_per_second",
                                            "epsilon", "seconds")}
        name = f"reach_{variant}{tag}_{method if uq else 'none'}_{Path(wm['dir']).name}"
        return self._stage(name, cfg, fn)

    def stage_seconds(self) -> dict[str, float]:
        return {k: float(v["seconds"]) for k, v in self.records.items()}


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

    def finish(self, fields: dict, md: str) -> dict:
        """results.json = the shared keys (experiment, preset, seeds, sizes, stage / total seconds,
        device) + ``fields``; results.md = ``md`` (also printed). Returns the results dict."""
        from unisafe_jax.io import device_info

        results = {"experiment": self.experiment, "preset": self.preset, "seeds": self.seeds,
                   "sizes": self.pipe.sizes, **fields, "stage_seconds": self.pipe.stage_seconds(),
                   "total_seconds": time.perf_counter() - self.t_start, "device": device_info()}
        write_outputs(self.out, results, md)
        print(md)
        return results


def start(parser, args, sizes: Sizes, failure: str, experiment: str) -> Run:
    """Shared start of every Dubins experiment: seeds, output directory, the ground-truth stage."""
    from unisafe_jax.cli import ensure_out_dir
    from unisafe_jax.groundtruth.grid import load_groundtruth

    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    out = ensure_out_dir(args.out)
    t_start = time.perf_counter()
    pipe = Pipeline(out, sizes, progress=args.progress)
    gt_rec = pipe.groundtruth(failure)
    gt = load_groundtruth(Path(gt_rec["dir"]) / "groundtruth.npz")
    return Run(out, [args.seed + i for i in range(args.seeds)], pipe, gt_rec, gt, t_start, experiment, args.preset)


# --- loading trained artefacts ---------------------------------------------------------------

def load_q(reach_dir: Path):
    """(q_fn(params, feat) -> (B, nA), params) of a DDQN trained by ``train_reachability``."""
    from flax import serialization

    from unisafe_jax.reachability import ddqn

    info = read_json(Path(reach_dir) / "reachability.json")
    if info.get("solver") != "ddqn":
        raise ValueError(f"{reach_dir}: the Dubins evaluation needs a DDQN (discrete) solver, got {info.get('solver')}")
    cfg = dict(info["config"])
    cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()}
    config = ddqn.DDQNConfig(**cfg)
    params = serialization.msgpack_restore((Path(reach_dir) / "params.msgpack").read_bytes())

    def q_fn(p, feat):
        return ddqn.q_values(config, 3, p, feat)
    return q_fn, params


def load_uncertainty_all_actions(uq_dir: Path, wm_dir: Path):
    """u(z (B, F)) -> (B, 3) for the three Dubins actions (one-hot)."""
    from unisafe_jax.uncertainty import load_uncertainty

    fn = load_uncertainty(Path(uq_dir), world_model_dir=wm_dir)["fn_all_actions"]
    eye = jnp.eye(3, dtype=jnp.float32)
    return lambda z: fn(z, eye)


def calibration_trajectory_scores(uq_dir: Path, alpha_trans: float) -> np.ndarray | None:
    """Per-trajectory conformal scores of a ``train_uncertainty`` run (for the histogram)."""
    from unisafe_jax.uncertainty import trajectory_scores

    f = Path(uq_dir) / "scores.npz"
    if not f.exists():
        return None
    z = np.load(f)
    return trajectory_scores(z["calibration_scores"], z["calibration_lengths"], alpha_trans)


# --- evaluation --------------------------------------------------------------------------------

def evaluate(out: Path, name: str, gt, wm_dir: Path, reach_dir: Path, failure: str, sizes: Sizes, seed: int,
             uq_dir: Path | None = None, method: str | None = None, epsilon: float | None = None,
             challenging: bool = True, rollouts: bool = True) -> dict:
    """Monitor classification on the evaluation grid + closed-loop safe rates; saves arrays."""
    from unisafe_jax.evaluation import dubins as ev
    from unisafe_jax.world_model import get_feat, load_world_model

    wm_config, wm_params = load_world_model(wm_dir)
    q_fn, q_params = load_q(reach_dir)
    key = jax.random.PRNGKey(1000 + seed)
    t0 = time.perf_counter()
    states = ev.evaluation_states(sizes.eval_xy, sizes.eval_theta)
    post = ev.encode_states(wm_params, wm_config, jnp.asarray(states), key, failure=failure,
                            image_size=sizes.image_size)
    feat = get_feat(post)
    q = np.asarray(jax.jit(q_fn)(q_params, feat))
    v = q.max(-1)
    from unisafe_jax.world_model import failure_margin
    lz = np.asarray(jax.jit(lambda p, f: failure_margin(p, wm_config, f))(wm_params, feat))
    gt_v = np.asarray(gt.value(jnp.asarray(states)))
    metrics = ev.score_monitor(v, gt_v)
    metrics_min = ev.score_monitor(np.minimum(v, lz), gt_v)
    u = None
    if uq_dir is not None and method is not None:
        ufn = load_uncertainty_all_actions(uq_dir, wm_dir)
        u = np.asarray(ufn(feat))
    t_mon = time.perf_counter() - t0

    t0 = time.perf_counter()
    k1, k2, k3, k4 = jax.random.split(jax.random.fold_in(key, 7), 4)
    roll_total = {"safe_rate": float("nan"), "num": 0, "trajectories": None}
    if rollouts:
        s_total = ev.initial_states(gt, sizes.rollouts_total, k1)
        roll_total = ev.closed_loop(q_fn, q_params, wm_params, wm_config, s_total, k2, failure=failure,
                                    image_size=sizes.image_size, steps=sizes.rollout_steps)
    roll_ch = {"safe_rate": float("nan"), "num": 0}
    if rollouts and challenging:
        s_ch = ev.initial_states(gt, sizes.rollouts_challenging, k3, challenging=True)
        roll_ch = ev.closed_loop(q_fn, q_params, wm_params, wm_config, s_ch, k4, failure=failure,
                                 image_size=sizes.image_size, steps=sizes.rollout_steps)
    t_roll = time.perf_counter() - t0
    np.savez_compressed(Path(out) / f"eval_{name}.npz", states=states, value=v, q=q, margin=lz, gt_value=gt_v,
                        uncertainty=u if u is not None else np.zeros((0,)),
                        rollout_states=roll_total["trajectories"][:64] if roll_total["trajectories"] is not None
                        else np.zeros((0,)))
    res = {**{k: metrics[k] for k in ("tpr", "tnr", "fpr", "recall", "precision", "f1", "balanced_accuracy",
                                     "accuracy")},
           "with_margin": {k: metrics_min[k] for k in ("tpr", "tnr", "fpr", "precision", "f1",
                                                       "balanced_accuracy")},
           "safe_total": roll_total["safe_rate"], "num_total": roll_total["num"],
           "safe_challenging": roll_ch["safe_rate"], "num_challenging": roll_ch["num"],
           "epsilon": epsilon, "monitor_seconds": t_mon, "rollout_seconds": t_roll,
           "eval_states": int(states.shape[0])}
    return res


def summarize(per_seed: dict[str, list[dict]]) -> dict[str, dict]:
    """Mean ± std over seeds of every numeric metric, per method."""
    from unisafe_jax.metrics import mean_std

    return {m: mean_std(rows) for m, rows in per_seed.items()}


def fmt(ms: dict, key: str, digits: int = 3) -> str:
    if key not in ms:
        return "–"
    m, sd, n = ms[key]["mean"], ms[key]["std"], ms[key]["n"]
    if not np.isfinite(m):
        return "–"
    return f"{m:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{m:.{digits}f}"


def paper_fmt(v) -> str:
    return "–" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v)


def write_outputs(out: Path, results: dict, md: str) -> None:
    write_json(Path(out) / "results.json", results)
    (Path(out) / "results.md").write_text(md)
    log(f"wrote {Path(out) / 'results.json'} and {Path(out) / 'results.md'}")


def check_rates(results: dict) -> list[str]:
    """Names of rate-like entries outside [0, 1] (used by the smoke tests)."""
    bad = []
    rate_keys = {"tpr", "tnr", "fpr", "recall", "precision", "f1", "balanced_accuracy", "accuracy",
                 "safe_total", "safe_challenging", "safe_rate"}

    def walk(obj, path):
        if isinstance(obj, dict):
            for k, v in obj.items():
                if k in rate_keys and isinstance(v, (int, float)) and np.isfinite(v) and not 0.0 <= v <= 1.0:
                    bad.append(f"{path}.{k}={v}")
                walk(v, f"{path}.{k}")
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                walk(v, f"{path}[{i}]")
    walk(results, "results")
    return bad


def dump(obj) -> str:
    return json.dumps(obj, indent=1, default=str)
