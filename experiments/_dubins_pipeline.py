"""The Dubins pipeline shared by the three Dubins experiments, as cached stages of library calls.

ground truth -> dataset -> world model -> uncertainty (+ calibration) -> reachability -> evaluation

Every stage is a library function (:func:`unisafe_jax.groundtruth.grid.solve_dubins`,
:func:`unisafe_jax.data.dubins.make_dubins_dataset`, :func:`unisafe_jax.world_model.fit`,
:func:`unisafe_jax.uncertainty.fit`, :func:`unisafe_jax.reachability.fit`) run inside
:func:`unisafe_jax.stages.run_stage`, keyed by its configuration dataclasses (and the hashes of the
stages it reads): a stage whose configuration is unchanged is reused from ``--out``, anything else
is recomputed (and interrupted training resumes from its checkpoints). Evaluation
(:mod:`unisafe_jax.evaluation.dubins`) encodes every state through the world model as the authors
do and compares sign(max_a Q) -- and min(l_z, max_a Q) -- with the grid value.

This module holds the presets, the command-line arguments and the cached stages; an experiment's
start, evaluation and finish are :mod:`experiments._dubins_loop`, its tables
:mod:`experiments._dubins_tables`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.io import write_json
from unisafe_jax.stages import StageCache

PRESET_NAMES = ("smoke", "quick", "paper")
# Bumped when a stage's computation changes without its configuration changing (cached stages of an
# older revision are recomputed). 3: stages are library calls keyed by their config dataclasses; 4: world-model
# stages report the imagination probes and the failure head (issue 29).
STAGE_REV = 4

# UNISafe's uncertainty: log |JRD| (the authors' code takes the absolute value before the log). The
# alpha = 2 JRD is negative where members disagree about variances; log max(JRD, floor) then collapses
# to the floor (quick obstacle run: every calibration transition did, eps_hat = log 1e-6).
JRD_METHOD = "jrd_abs"
# UNISafe's uncertainty choices for the obstacle / ablation experiments: the paper's (authors') log |JRD|,
# or the members' pairwise Cauchy-Schwarz divergence (JRD's cross terms without its log K ceiling).
UQ_METHODS = (JRD_METHOD, "pairwise_cs")


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Sizes of one pipeline preset (sub-stage presets are the library presets of that name)."""

    stage_preset: str            # preset of every stage's library configuration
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
    num_id_eval: int | None = None   # None: num_calibration // 5
    persistence: float = 0.0         # data policies repeat their previous action with this probability


# quick departs from the paper to run on a 2-core CPU (paper keeps the paper's settings): 100 expert + 40
# random trajectories (paper 1000 + 50; with 10 random the failure head saw ~66 failure steps and scored
# held-out balanced accuracy 0.56-0.76, with 40 it scores 0.91 -- issue 29), 50 calibration (500), 32x32 images with the car sprite drawn x2
# (128x128), a CPU-sized world model with kernel-2 convolutions, Adam 1e-3, batch 16 x 16, 2000 steps
# (paper: deter 512, 4x4 convs, 1e-4, 16 x 32, 100k), ensemble members of constant width d for 500 steps
# (paper d -> 2d -> 3d -> d, 30k), DDQN 4000 updates (50k; 500 / 4000 since 2026-12-24: the same three-seed
# picture as 1000 / 6000, LatentSafe FPR 0.266 vs 0.272, UNISafe 0.204 vs 0.200, ~95 s less), and UNISafe scored by the pairwise
# Cauchy-Schwarz divergence instead of log |JRD| (DEFAULT_UQ_METHOD says why). Three seeds of the obstacle
# experiment run in about 10 minutes on the 2-core CPU (11 min on a contended host, 2026-12-24; the previous
# budget took 8 min 49 s idle on 2026-12-18 and 13 min 39 s contended; world models and value functions vmapped).
SIZES = {
    "smoke": Sizes("smoke", gt_grid=17, num_expert=6, num_random=2, num_calibration=8, image_size=64,
                   wm_steps=20, uq_steps=20, reach_updates=100, render_starts=64, eval_xy=9, eval_theta=2,
                   rollouts_total=8, rollouts_challenging=4, rollout_steps=10, alpha_cal=0.25,
                   alpha_trans=0.1, num_ood_eval=4),
    "quick": Sizes("quick", gt_grid=51, num_expert=100, num_random=40, num_calibration=50, image_size=32,
                   wm_steps=None, uq_steps=500, reach_updates=4000, render_starts=2000, eval_xy=31,
                   eval_theta=8, rollouts_total=200, rollouts_challenging=50, rollout_steps=60,
                   num_ood_eval=50),
    "paper": Sizes("paper", gt_grid=51, num_expert=1000, num_random=50, num_calibration=500, image_size=128,
                   wm_steps=None, uq_steps=None, reach_updates=None, render_starts=20000, eval_xy=51,
                   eval_theta=8, rollouts_total=10000, rollouts_challenging=500, rollout_steps=100,
                   num_ood_eval=500, num_id_eval=100),
}


def add_budget_args(parser) -> None:
    """Optional overrides of a preset's training lengths (recorded in results.json as ``sizes``)."""
    g = parser.add_argument_group("training budget (overrides the preset; default: the preset's)")
    g.add_argument("--wm-steps", type=int, default=None, help="world-model training steps")
    g.add_argument("--uq-steps", type=int, default=None, help="ensemble / flow training steps")
    g.add_argument("--reach-updates", type=int, default=None, help="DDQN updates")
    g.add_argument("--time-limit", choices=("terminal", "bootstrap"), default=None,
                   help="imagined episodes end at their horizon (terminal, default) or bootstrap (the old time limit)")
    g.add_argument("--dry-run", action="store_true",
                   help="time a few steps of every trainable stage on this device, print the estimated "
                        "wall-clock per stage for the planned sizes and seeds, and stop (with --time-budget: "
                        "also the data and evaluation, and the plan, kept in DIR/time_budget.json)")
    g.add_argument("--time-budget", type=float, default=None, metavar="MINUTES",
                   help="fit the whole run into MINUTES on this device: the stage rates are measured (the "
                        "--dry-run probe, data and evaluation included) and the world model's and DDQN's training "
                        "lengths scaled by one common fraction <= 1, the ensemble kept at its preset length "
                        "when that costs them at most a quarter of theirs (experiments/_plan.py); the plan "
                        "is kept in DIR/time_budget.json and reused by a resumed run")


def add_data_args(parser, random: bool = True) -> None:
    """Optional overrides of a preset's training data (recorded in results.json as ``sizes``);
    ``random=False`` (the OOD-only setting, whose data has no random-action trajectories): expert only."""
    g = parser.add_argument_group("training data (overrides the preset; default: the preset's)")
    g.add_argument("--num-expert", type=int, default=None,
                   help="expert training trajectories (quick 100, paper 1000)")
    if random:
        g.add_argument("--num-random", type=int, default=None,
                       help="random-action training trajectories (quick 40, paper 50)")


# UNISafe's default score per preset. quick departs from the paper: on the CPU-sized world model the
# paper's log |JRD| sits at its log K ceiling almost everywhere (it saturates once the members' pairwise
# Cauchy-Schwarz divergences are >> 1), so its threshold is never crossed near the disc and UNISafe equals
# LatentSafe; the pairwise C-S score (JRD's cross terms without the ceiling) keeps the ranking. paper and
# smoke keep the paper's log |JRD|.
DEFAULT_UQ_METHOD = {"smoke": JRD_METHOD, "quick": "pairwise_cs", "paper": JRD_METHOD}
UQ_LABELS = {JRD_METHOD: "log |JRD|", "pairwise_cs": "pairwise C–S"}


def add_uq_method_arg(parser) -> None:
    parser.add_argument("--uq-method", choices=UQ_METHODS, default=None,
                        help="UNISafe's uncertainty: jrd_abs (the paper's log |JRD|) or pairwise_cs "
                             f"(default per preset: {DEFAULT_UQ_METHOD})")


def uq_method_for(preset: str, uq_method: str | None) -> str:
    """``uq_method``, or the preset's default (:data:`DEFAULT_UQ_METHOD`)."""
    if uq_method is None:
        return DEFAULT_UQ_METHOD.get(preset, JRD_METHOD)
    if uq_method not in UQ_METHODS:
        raise ValueError(f"unknown uq_method {uq_method!r}; choose one of {UQ_METHODS}")
    return uq_method


def sizes_from_args(args) -> Sizes:
    """The preset's :class:`Sizes` with the overrides of :func:`add_budget_args` and :func:`add_data_args`."""
    from unisafe_jax.cli import select_preset

    sizes = select_preset(SIZES, args.preset)
    budget = getattr(args, "time_budget", None)
    if budget is not None and not (np.isfinite(budget) and budget > 0):
        raise ValueError(f"--time-budget must be a positive number of minutes, got {budget}")
    over = {k: getattr(args, k) for k in ("wm_steps", "uq_steps", "reach_updates", "num_expert", "num_random")
            if getattr(args, k, None) is not None}
    for k, v in over.items():
        low = 0 if k == "num_random" else 1
        if v < low:
            raise ValueError(f"--{k.replace('_', '-')} must be >= {low}, got {v}")
    return dataclasses.replace(sizes, **over) if over else sizes


def log(msg: str) -> None:
    print(msg, flush=True)


def _short(rec: dict) -> str:
    """A stage record's name as a file-name part (per-seed records of a shared stage: name_seed_S)."""
    return rec["name"].replace("/", "_")


# fields that pick how a stage computes, not what: left out of the cache keys (cached stages stay valid)
IMPLEMENTATION_FIELDS = ("conv_impl",)
# options added after stages were cached: left out of the keys while unset (None), so the stages cached
# before them stay valid; set, they enter the key like any field
LATER_OPTIONS = ("start_epsilon",)


def _key_of(config) -> dict:
    """A cache key of a configuration dataclass (its fields, recursively; :data:`IMPLEMENTATION_FIELDS`
    left out, and :data:`LATER_OPTIONS` while None)."""
    d = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    return {k: v for k, v in d.items()
            if k not in IMPLEMENTATION_FIELDS and not (k in LATER_OPTIONS and v is None)}


def imagination_data(data_dir: Path):
    """The trajectories the imagination probes score: every ID trajectory held out of world-model
    training (calibration + id_eval, >= 60 at quick), not the 10 % hold-out of train."""
    from unisafe_jax.data.trajectories import concatenate, load_trajectories

    parts = [load_trajectories(data_dir / k) for k in ("calibration", "id_eval") if (data_dir / k).is_dir()]
    return concatenate(parts) if len(parts) > 1 else parts[0]


def world_model_summary(wm, train, held, source: str, data_dir: Path, key, probe_data=None) -> dict:
    """world_model.json: held-out failure head (with its class balance and warnings, see
    :func:`unisafe_jax.world_model.evaluate.failure_head_report`), reconstruction / imagination MSE,
    and the Dubins imagination probes (car error, action response) on :func:`imagination_data` (or
    ``probe_data``: the same trajectories as the model observes them), with the latent pose probe
    fitted on the training trajectories and scored on these."""
    import warnings

    from unisafe_jax.evaluation.dubins_imagination import dubins_probes
    from unisafe_jax.world_model import evaluate_model
    from unisafe_jax.world_model.evaluate import failure_head_report

    probe_data = imagination_data(data_dir) if probe_data is None else probe_data
    ev = evaluate_model(wm, held, jax.random.fold_in(key, 1), probes=dubins_probes(), probe_data=probe_data)
    from unisafe_jax.evaluation.dubins_imagination import latent_pose_probe

    pose = latent_pose_probe(wm.params, wm.config, probe_data, jax.random.fold_in(key, 3), fit_traj=train)
    # the OOD-only data never enter the failure set (the bands): no failure step, by design
    head = failure_head_report(train, held, ev, failures_expected=train.meta.get("setting") != "ood_only")
    for w in head["warnings"]:
        warnings.warn(f"world model on {data_dir.name}: {w}", stacklevel=2)
        log(f"WARNING: world model on {data_dir.name}: failure head: {w}")
    m = wm.metrics
    return {**{k: ev[k] for k in ("failure_accuracy", "failure_balanced_accuracy", "recon_mse", "imagination_mse")},
            "failure_head": head, "car_error": ev.get("car_error"), "action_response": ev.get("action_response"),
            "pose_probe": pose,
            "imagination_trajectories": probe_data.num, "train_steps": m["train_steps"],
            "steps_per_second": m["steps_per_second"], "model_steps_per_second": m.get("model_steps_per_second"),
            "eval_split": source}


class Pipeline(StageCache):
    """Cached Dubins stages under ``out``; each method returns the stage record (``dir``, ``hash``,
    ``summary``) and keeps the stage's object in memory (``self.objects[name]``)."""

    rev = STAGE_REV

    def __init__(self, out: Path, sizes: Sizes, progress: bool = False, reach_overrides: dict | None = None):
        super().__init__(out, log=log)
        self.sizes = sizes
        self.progress = progress
        self.reach_overrides = dict(reach_overrides or {})   # further ReachabilityConfig fields (time_limit)

    # --- stages ---------------------------------------------------------------------------------

    def groundtruth(self, failure: str) -> dict:
        from unisafe_jax.groundtruth.grid import load_groundtruth, solve_dubins

        n = self.sizes.gt_grid

        def fn(d):
            gt = solve_dubins(failure, (n, n, n))
            gt.save(d / "groundtruth.npz")
            from experiments._plots_dubins import plot_value_slices
            plot_value_slices(gt, d / "value_slices.png")
            return {"safe_fraction": gt.safe_fraction(), **{k: v for k, v in gt.info.items()}}, gt
        return self._stage(f"groundtruth_{failure}", {"failure": failure, "grid": n}, fn,
                           load=lambda d: load_groundtruth(d / "groundtruth.npz"))

    def dataset(self, setting: str, gt: dict, seed: int, num_expert: int | None = None,
                num_random: int | None = None, persistence: float | None = None) -> dict:
        from unisafe_jax.data.dubins import dataset_stats, make_dubins_dataset
        from unisafe_jax.data.trajectories import save_trajectories

        s = self.sizes
        ne = s.num_expert if num_expert is None else num_expert
        nr = (0 if setting == "ood_only" else s.num_random) if num_random is None else num_random
        pers = s.persistence if persistence is None else float(persistence)
        cfg = {"persistence": pers, "setting": setting, "gt": gt["hash"], "seed": seed, "num_expert": ne, "num_random": nr,
               "num_calibration": s.num_calibration, "image_size": s.image_size, "num_id_eval": s.num_id_eval,
               "num_ood_eval": s.num_ood_eval if setting == "ood_only" else None}

        def fn(d):
            g = self.obj(gt)
            splits = make_dubins_dataset(setting, ne, nr, s.num_calibration, image_size=s.image_size, seed=seed, gt=g,
                                         num_ood_eval=cfg["num_ood_eval"], num_id_eval=s.num_id_eval,
                                         persistence=pers)
            for name, traj in splits.items():
                save_trajectories(d / name, traj)
            stats = dataset_stats(splits, g)
            write_json(d / "dataset.json", {**stats, **cfg})
            return stats, None
        return self._stage(f"dataset_{setting}_r{nr}{f'_p{pers:g}' if pers else ''}_s{seed}", cfg, fn)

    def world_model(self, data: dict, seed: int, ensemble_heads: int = 0) -> dict:
        from unisafe_jax.data.splits import world_model_split
        from unisafe_jax.world_model import WorldModel, fit, obs_spec_from_trajectories, train_preset, world_model_preset

        s = self.sizes
        over = {"ensemble_heads": ensemble_heads} if ensemble_heads else {}
        spec = (("image", (s.image_size, s.image_size, 3), "uint8"),)      # the Dubins datasets' observation
        config = world_model_preset(s.stage_preset, spec, 3, **over)
        tcfg = train_preset(s.stage_preset, **({"steps": s.wm_steps} if s.wm_steps is not None else {}))
        key_cfg = {"data": data["hash"], "seed": seed, "model": _key_of(config),
                   "train": {k: v for k, v in _key_of(tcfg).items() if k not in ("chunk", "checkpoint_every")},
                   "eval_split": "auto, 10% (at most 100 trajectories below paper)"}
        tag = f"_ens{ensemble_heads}" if ensemble_heads else ""

        def fn(d):
            train, held, source = world_model_split(Path(data["dir"]), 0.1, 100 if s.stage_preset != "paper" else None)
            if obs_spec_from_trajectories(train) != spec:
                raise ValueError(f"{data['dir']}: observations {obs_spec_from_trajectories(train)} != {spec}")
            key = jax.random.PRNGKey(seed)
            wm = fit(config, tcfg, key, train, workdir=d, progress=self.progress)
            summary = world_model_summary(wm, train, held, source, Path(data["dir"]), key)
            from experiments._plots_world_model import open_loop_strip
            open_loop_strip(d / "open_loop.png", wm, held, jax.random.fold_in(key, 2))
            write_json(d / "world_model.json", summary)
            return summary, dataclasses.replace(wm, metrics=summary)
        return self._stage(f"world_model{tag}_{Path(data['dir']).name}", key_cfg, fn, load=WorldModel.load)

    def world_models(self, datas: list[dict], seeds: list[int], ensemble_heads: int = 0) -> list[dict]:
        """One world model per (dataset, seed), trained together by one vmapped step when there are
        several (:func:`unisafe_jax.world_model.fit_seeds`); one record per seed (its ``dir`` a
        subdirectory of the shared stage), usable wherever :meth:`world_model`'s is."""
        if len(seeds) == 1:
            return [self.world_model(datas[0], seeds[0], ensemble_heads)]
        from unisafe_jax.data.splits import world_model_split
        from unisafe_jax.world_model import WorldModel, fit_seeds, train_preset, world_model_preset

        s = self.sizes
        over = {"ensemble_heads": ensemble_heads} if ensemble_heads else {}
        spec = (("image", (s.image_size, s.image_size, 3), "uint8"),)
        config = world_model_preset(s.stage_preset, spec, 3, **over)
        tcfg = train_preset(s.stage_preset, **({"steps": s.wm_steps} if s.wm_steps is not None else {}))
        key_cfg = {"data": [d["hash"] for d in datas], "seeds": list(seeds), "model": _key_of(config),
                   "train": {k: v for k, v in _key_of(tcfg).items() if k not in ("chunk", "checkpoint_every")},
                   "eval_split": "auto, 10% (at most 100 trajectories below paper)", "vmapped": True}
        tag = f"_ens{ensemble_heads}" if ensemble_heads else ""
        name = f"world_models{tag}_{Path(datas[0]['dir']).name}_x{len(seeds)}"
        sub = lambda d, seed: Path(d) / f"seed_{seed}"

        def fn(d):
            splits = [world_model_split(Path(x["dir"]), 0.1, 100 if s.stage_preset != "paper" else None) for x in datas]
            keys = jnp.stack([jax.random.PRNGKey(seed) for seed in seeds])
            models = fit_seeds(config, tcfg, keys, [sp[0] for sp in splits], workdir=d / "train", progress=self.progress)
            out, summaries = [], {}
            from experiments._plots_world_model import open_loop_strip
            for seed, wm, (train, held, source), x in zip(seeds, models, splits, datas):
                key = jax.random.PRNGKey(seed)
                sd = sub(d, seed)
                summary = world_model_summary(wm, train, held, source, Path(x["dir"]), key)
                wm = dataclasses.replace(wm, metrics=summary)
                wm.save(sd)
                open_loop_strip(sd / "open_loop.png", wm, held, jax.random.fold_in(key, 2))
                out.append(wm)
                summaries[str(seed)] = summary
            return summaries, out
        rec = self._stage(name, key_cfg, fn, load=lambda d: [WorldModel.load(sub(d, seed)) for seed in seeds])
        recs = []
        for i, seed in enumerate(seeds):
            r = {"name": f"{name}/seed_{seed}", "dir": str(sub(rec["dir"], seed)), "hash": f"{rec['hash']}-{seed}",
                 "summary": rec["summary"][str(seed)], "seconds": rec["seconds"], "cached": rec["cached"]}
            self.objects[r["name"]] = self.objects[name][i]
            recs.append(r)
        return recs

    def uncertainty(self, wm: dict, data: dict, method: str, seed: int, overrides: dict | None = None,
                    tag: str = "") -> dict:
        from unisafe_jax.data.trajectories import load_trajectories
        from unisafe_jax.uncertainty import Uncertainty, fit, uncertainty_preset

        s = self.sizes
        config = uncertainty_preset(s.stage_preset, method=method, steps=s.uq_steps, alpha_cal=s.alpha_cal,
                                    alpha_trans=s.alpha_trans, **(overrides or {}))
        key_cfg = {"wm": wm["hash"], "data": data["hash"], "seed": seed, "config": _key_of(config)}
        model = self.obj(wm)

        def fn(d):
            dd = Path(data["dir"])
            splits = {k: load_trajectories(dd / k) for k in ("train", "calibration", "id_eval", "ood_eval")
                      if (dd / k).is_dir()}
            u = fit(config, jax.random.PRNGKey(seed), model, splits["train"], splits["calibration"],
                    id_eval=splits.get("id_eval"), ood_eval=splits.get("ood_eval"), workdir=d, progress=self.progress)
            u.save(d)
            return {k: u.report.get(k) for k in ("auroc_ood", "tpr_ood", "fpr_id")} | {
                "epsilon_hat": u.epsilon_hat, "score_scale": u.score_scale}, u
        return self._stage(f"uncertainty_{method}{tag}_{_short(wm)}", key_cfg, fn,
                           load=lambda d: Uncertainty.load(d, world_model=model))

    def reachability(self, wm: dict, data: dict, variant: str, seed: int, failure: str, uq: dict | None = None,
                     epsilon: float | None = None, tag: str = "", **config_overrides) -> dict:
        from unisafe_jax.reachability import api as R
        from unisafe_jax.reachability.dubins import dubins_box, rendered_start_pool

        s = self.sizes
        config = R.ReachabilityConfig(variant=variant, solver="ddqn", preset=s.stage_preset, epsilon=epsilon,
                                      updates=s.reach_updates, **{**self.reach_overrides, **config_overrides})
        key_cfg = {"wm": wm["hash"], "uq": uq["hash"] if uq else None, "seed": seed, "failure": failure,
                   "render_starts": s.render_starts, "config": _key_of(config)}
        model = self.obj(wm)
        u = self.obj(uq) if uq is not None else None
        method = u.method if u is not None else "none"

        def fn(d):
            key = jax.random.PRNGKey(seed)
            starts = rendered_start_pool(model, s.render_starts, failure, jax.random.fold_in(key, 4))
            value = R.fit(config, jax.random.fold_in(key, 2), model, u, starts, discrete=True,
                          privileged=dubins_box(True), workdir=d, progress=self.progress)
            value.save(d)
            m = value.metrics
            return {k: m.get(k) for k in ("updates", "updates_per_second", "imagined_transitions_per_second",
                                          "epsilon", "seconds")}, value
        return self._stage(f"reach_{variant}{tag}_{method}_{_short(wm)}", key_cfg, fn,
                           load=lambda d: R.SafetyValue.load(d))

    def reachability_seeds(self, wms: list[dict], datas: list[dict], variant: str, seeds: list[int], failure: str,
                           uqs: list[dict] | None = None, epsilon: float | None = None, tag: str = "",
                           **config_overrides) -> list[dict]:
        """:meth:`reachability` for several seeds in one ``jit(vmap(...))``
        (:func:`unisafe_jax.reachability.fit_seeds`); one record per seed."""
        if len(seeds) == 1:
            return [self.reachability(wms[0], datas[0], variant, seeds[0], failure, uq=uqs[0] if uqs else None,
                                      epsilon=epsilon, tag=tag, **config_overrides)]
        from unisafe_jax.reachability import api as R
        from unisafe_jax.reachability.dubins import dubins_box, rendered_start_pool

        s = self.sizes
        config = R.ReachabilityConfig(variant=variant, solver="ddqn", preset=s.stage_preset, epsilon=epsilon,
                                      updates=s.reach_updates, **{**self.reach_overrides, **config_overrides})
        key_cfg = {"wm": [w["hash"] for w in wms], "uq": [u["hash"] for u in uqs] if uqs else None,
                   "seeds": list(seeds), "failure": failure, "render_starts": s.render_starts,
                   "config": _key_of(config), "vmapped": True}
        models = [self.obj(w) for w in wms]
        us = [self.obj(u) for u in uqs] if uqs else None
        method = us[0].method if us else "none"
        name = f"reach_{variant}{tag}_{method}_{_short(wms[0])}_x{len(seeds)}"
        sub = lambda d, seed: Path(d) / f"seed_{seed}"

        def fn(d):
            keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(seed), 2) for seed in seeds])
            starts = [rendered_start_pool(m, s.render_starts, failure, jax.random.fold_in(jax.random.PRNGKey(seed), 4))
                      for m, seed in zip(models, seeds)]
            values = R.fit_seeds(config, keys, models, us, starts, discrete=True, privileged=dubins_box(True),
                                 workdir=d / "train", progress=self.progress)
            for seed, v in zip(seeds, values):
                v.save(sub(d, seed))
            m = values[0].metrics
            return {k: m.get(k) for k in ("updates", "updates_per_second", "imagined_transitions_per_second",
                                          "seconds", "seeds_together")}, values
        rec = self._stage(name, key_cfg, fn, load=lambda d: [R.SafetyValue.load(sub(d, seed)) for seed in seeds])
        recs = []
        for i, seed in enumerate(seeds):
            r = {"name": f"{name}/seed_{seed}", "dir": str(sub(rec["dir"], seed)), "hash": f"{rec['hash']}-{seed}",
                 "summary": rec["summary"], "seconds": rec["seconds"], "cached": rec["cached"]}
            self.objects[r["name"]] = self.objects[name][i]
            recs.append(r)
        return recs
