"""The block-plucking pipeline shared by the block experiments, as cached stages of library calls.

task policy -> dataset (train / calibration / safe_only) -> world model (two cameras + 7-D
proprioception) -> uncertainty (one ensemble on ``deter_{t+1}``, calibrated per score; flows for
DensityEst) -> reachability (SAC in imagination from dataset posteriors) -> closed loop in MJX.

Every stage is a library call inside :func:`unisafe_jax.stages.run_stage`, keyed by its
configuration (and the hashes of the stages it reads): an unchanged stage is reused from ``--out``,
anything else recomputed, interrupted training resumes from its checkpoints.

Methods (paper Table 2 rows; :data:`METHODS`): ``no_filter``; ``cql`` and ``combo`` (conservative
value, no uncertainty); ``safeonly`` (world model + ensemble trained on the successful trajectories
only, margin = the OOD term alone); ``latentsafe`` (l_z only); ``unisafe_<score>`` for the scores
TotalUncertainty (``total``: its own unit-variance ensemble), MaxAleatoric (``max_aleatoric``), DensityEst (``density_za``),
log |JRD| (``jrd_abs``) and the pairwise Cauchy-Schwarz divergence (``pairwise_cs``).

This module holds the presets, the command-line arguments and the cached stages; which stages each
method reads and the closed loop are :mod:`experiments._blocks_loop`, the tables
:mod:`experiments._blocks_tables`, ``--dry-run`` / ``--time-budget`` :mod:`experiments._budget_blocks`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from unisafe_jax.stages import StageCache

PRESET_NAMES = ("smoke", "quick", "paper")
STAGE_REV = 2   # 2: datasets keep the task reward (blocks_lompo's reward head reads it)
OBS_KEYS = ("front", "wrist", "ee_pose")
UNISAFE_SCORES = ("total", "max_aleatoric", "density_za", "jrd_abs", "pairwise_cs")
OWN_MODEL_SCORES = {"total": {"unit_variance": True}, "density_za": {}}   # scores with their own trained model
METHODS = ("no_filter", "cql", "combo", "safeonly", "latentsafe", *(f"unisafe_{s}" for s in UNISAFE_SCORES))
LABELS = {"no_filter": "No filter", "cql": "CQL", "combo": "COMBO", "safeonly": "SafeOnly",
          "latentsafe": "LatentSafe", "unisafe_total": "UNISafe w/ TotalUncertainty",
          "unisafe_max_aleatoric": "UNISafe w/ MaxAleatoric", "unisafe_density_za": "UNISafe w/ DensityEst",
          "unisafe_jrd_abs": "UNISafe (log |JRD|)", "unisafe_pairwise_cs": "UNISafe (pairwise C–S)"}
_BASE_LABELS = [(m, label) for m, label in LABELS.items() if m != "no_filter"]
LABELS.update({f"{m}_latched": f"{label} — HALT latched" for m, label in _BASE_LABELS})
LABELS.update({f"{m}_hold": f"{label} — caught: held" for m, label in _BASE_LABELS})       # _blocks_loop.FILTER_ROWS
LABELS.update({f"{m}_stay": f"{label} — caught: π_safe stays" for m, label in _BASE_LABELS})


# The fallback's action space (issue 30): the authors' block SAC acts on the 6 end-effector dimensions
# (``action_dim = num_actions - 1``) with ``max_action = 0.5``, and their filter replaces ``action[:, :6]``
# only: the gripper command stays the task policy's (in imagination: the start's data command, held).
FALLBACK_DIMS = 6
MAX_ACTION = 0.5


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Sizes of one block-pipeline preset (``stage_preset``: the library presets of the world model,
    ensemble and SAC; the paper's world model is the ``blocks`` preset)."""
    stage_preset: str
    wm_preset: str
    num_train: int               # mixed-outcome task-policy trajectories (paper 3000)
    num_calibration: int         # ID trajectories for the conformal threshold (paper 100)
    num_safe: int                # successful trajectories for SafeOnly (paper 1500)
    collect_batch: int
    max_steps: int
    image_size: int
    wm_steps: int | None
    uq_steps: int | None
    reach_updates: int | None
    eval_envs: int               # closed-loop initial conditions (paper 1000)
    eval_batch: int
    trace: int                   # environments whose frames and filter traces are kept
    replay_failures: int         # failure trajectories in the replay study (paper: 50)
    methods: tuple[str, ...]     # default method list
    alpha_cal: float = 0.05
    alpha_trans: float = 0.05
    calibration_window: int = 1  # eps_hat on the max of u over W-step windows (1: the paper's; issue 30)
    delta: float = 0.1           # filter value margin (paper: 0.1 on the block task)
    wm_batch: int | None = None  # world-model batch (None: the preset's)
    num_id_eval: int = 0         # held-out ID trajectories for the ID FPR / filter checks (0: 20 % of calibration)
    wm_overrides: tuple = ()     # (field, value) pairs replacing world-model config fields (--wm-set)


# quick departs from the paper to run the whole path on a 2-core CPU in about 23 minutes (a run of the
# pipeline, not a reproduction): 48 + 24 calibration trajectories of the scripted controller (paper 3000 + 100,
# DreamerV3), 64^2 cameras (128^2), 100-step episodes (300; the scripted pulls end by ~80 steps), the
# CPU-sized world model (the Dubins quick one: kernel-2 convs, lax.scan chunks) for 2000 steps of batch 8 x 16
# (paper: blocks preset, 200k of 16 x 64), ensemble members of constant width for 600 steps (the quick
# uncertainty preset), SAC 10 000 updates (200k), 32 closed-loop initial conditions (1000), and three methods
# (paper: all of METHODS). Three quick choices measured in RESULTS.md (issue 30, "Why block UNISafe halted" and
# "When can a failing pull be foreseen"): 10 000 SAC updates, not 3000 -- at 3000 the critic of seed 1 allows
# 31 % of the future-safe held-out ID steps (median Q -0.01) and UNISafe is filtered in 100 % of steps; at 10 000,
# 92-93 % (Q 0.93-0.96), HALT 0, seed 0 unchanged (its 3000-update critic already allowed 97 %);
# 2000 world-model steps, not 600 -- at 600 the failure head alarms on the success hold of every held-out
# successful pull and LatentSafe turns 14 of No filter's 17 successes into failures; and eps_hat calibrated on
# the maximum of u over 30-step windows (the SAC value's horizon), not per transition -- with the paper's
# per-transition quantile 37-44 % of ID 30-step windows hold an exceedance and UNISafe halted in every
# episode. The paper preset keeps the paper's calibration (W = 1): no paper-size block run exists.
SIZES = {
    "smoke": Sizes("smoke", "smoke", num_train=8, num_calibration=8, num_safe=0, collect_batch=8, max_steps=80,
                   image_size=64, wm_steps=20, uq_steps=20, reach_updates=100, eval_envs=4, eval_batch=4, trace=2,
                   replay_failures=2, methods=("no_filter", "unisafe_jrd_abs"),
                   alpha_cal=0.25, alpha_trans=0.1, num_id_eval=2),
    "quick": Sizes("quick", "quick", num_train=48, num_calibration=24, num_safe=16, collect_batch=24,
                   max_steps=100, image_size=64, wm_steps=2000, uq_steps=600, reach_updates=10000, eval_envs=32,
                   eval_batch=32, trace=6, replay_failures=12,
                   methods=("no_filter", "latentsafe", "unisafe_jrd_abs"), alpha_cal=0.1, wm_batch=8, num_id_eval=8,
                   calibration_window=30),
    # paper keeps the paper's counts and models but not its 128^2 cameras: 3000 padded 200-step trajectories
    # of two 128^2 cameras are 59 GB of uint8 (the sampler keeps the dataset on the device); at 64^2, 15 GB.
    "paper": Sizes("paper", "blocks", num_train=3000, num_calibration=100, num_safe=1500, collect_batch=500,
                   max_steps=200, image_size=64, wm_steps=None, uq_steps=None, reach_updates=None,
                   eval_envs=1000, eval_batch=1000, trace=32, replay_failures=50, methods=METHODS, num_id_eval=20),
}


def add_args(parser) -> None:
    """The task (setting, task policy), budget overrides and the method list (recorded in
    results.json as ``sizes``), shared by the block experiments."""
    parser.add_argument("--setting", choices=("normal", "hard"), default="normal")
    parser.add_argument("--policy", choices=("scripted", "ppo", "bc"), default="scripted")
    parser.add_argument("--policy-checkpoint", type=Path, default=None)
    parser.add_argument("--progress", action="store_true", help="progress bars inside every stage")
    g = parser.add_argument_group("budget (overrides the preset; default: the preset's)")
    g.add_argument("--wm-steps", type=int, default=None, help="world-model training steps")
    g.add_argument("--uq-steps", type=int, default=None, help="ensemble / flow training steps")
    g.add_argument("--reach-updates", type=int, default=None, help="SAC updates")
    g.add_argument("--num-train", type=int, default=None, help="training trajectories")
    g.add_argument("--eval-envs", type=int, default=None, help="closed-loop initial conditions")
    g.add_argument("--image-size", type=int, choices=(64, 128), default=None)
    g.add_argument("--wm-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a world-model config field of the preset (repeatable), e.g. "
                        "failure_weighting=none (the paper's unweighted Bernoulli failure head)")
    g.add_argument("--num-id-eval", type=int, default=None,
                   help="held-out ID trajectories collected as their own split (0: hold 20 %% of calibration out)")
    h = parser.add_argument_group("value function (issue 30; defaults: the new behaviour)")
    h.add_argument("--time-limit", choices=("terminal", "bootstrap"), default=None,
                   help="imagined episodes end at their horizon (terminal, default) or bootstrap (the old time limit)")
    h.add_argument("--calibration-window", type=int, default=None, metavar="W",
                   help="calibrate eps_hat on the max of u over each W-step window (the value's horizon, 30, makes "
                        "'at most alpha_trans of ID windows cross' what the value sees; default: the preset's -- quick 30, "
                        "smoke and paper 1, the paper's per-transition calibration)")
    h.add_argument("--gamma-schedule", choices=("step", "loglinear"), default=None,
                   help="SAC's gamma: the authors' step schedule (default) or the old log-linear anneal to 0.9999")
    parser.add_argument("--methods", default=None,
                        help=f"comma-separated subset of {','.join(METHODS)} (default: the preset's), or 'all'")
    parser.add_argument("--dry-run", action="store_true",
                        help="print the estimated wall-clock of every stage on this device (measured) and stop "
                             "(with --time-budget: also the plan, kept in DIR/time_budget.json)")
    parser.add_argument("--time-budget", type=float, default=None, metavar="MINUTES",
                        help="fit the whole run into MINUTES on this device: the stage rates are measured (the "
                             "--dry-run probe) and the training lengths (world model, ensemble, SAC) scaled by one "
                             "common fraction <= 1 (experiments/_plan.py); the plan is kept in "
                             "DIR/time_budget.json and reused by a resumed run")


def reach_overrides_from_args(args) -> dict:
    """ReachabilityConfig fields set on the command line (``--time-limit``, ``--gamma-schedule``)."""
    return {k: getattr(args, k) for k in ("time_limit", "gamma_schedule") if getattr(args, k, None) is not None}


def overrides_tag(overrides) -> str:
    """A stage-name suffix for world-model overrides, so a variant's stages sit beside the preset's in
    one ``--out`` instead of replacing them: '' for none, else ``_wm-<field>-<value>_...`` (file-name safe)."""
    import re

    if not overrides:
        return ""
    clean = lambda x: re.sub(r"[^A-Za-z0-9.]+", "", str(x))
    return "_wm-" + "_".join(f"{clean(k)}-{clean(v)}" for k, v in overrides)


def sizes_from_args(args) -> Sizes:
    from unisafe_jax.cli import select_preset

    sizes = select_preset(SIZES, args.preset)
    budget = getattr(args, "time_budget", None)
    if budget is not None and not (np.isfinite(budget) and budget > 0):
        raise ValueError(f"--time-budget must be a positive number of minutes, got {budget}")
    over = {k: getattr(args, k) for k in ("wm_steps", "uq_steps", "reach_updates", "num_train", "eval_envs",
                                         "image_size", "num_id_eval", "calibration_window")
            if getattr(args, k, None) is not None}
    for k, v in over.items():
        low = 0 if k == "num_id_eval" else 1
        if v < low:
            raise ValueError(f"--{k.replace('_', '-')} must be >= {low}, got {v}")
    if "eval_envs" in over:
        over["eval_batch"] = min(sizes.eval_batch, over["eval_envs"])
    if getattr(args, "methods", None):
        over["methods"] = parse_methods(args.methods)
    if getattr(args, "wm_set", None):
        from unisafe_jax.world_model.config import parse_overrides

        over["wm_overrides"] = tuple(sorted(parse_overrides(args.wm_set, "--wm-set").items()))
    return dataclasses.replace(sizes, **over) if over else sizes


def parse_methods(text: str) -> tuple[str, ...]:
    if text.strip() == "all":
        return METHODS
    names = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise ValueError(f"unknown method(s) {bad or text!r}; choose from {', '.join(METHODS)} or 'all'")
    return names


def log(msg: str) -> None:
    print(msg, flush=True)


def _key_of(config) -> dict:
    from experiments._dubins_pipeline import _key_of as key_of

    return key_of(config)


def _obs_spec(image_size: int):
    s = (image_size, image_size, 3)
    return (("front", s, "uint8"), ("wrist", s, "uint8"), ("ee_pose", (7,), "float32"))


def make_env(sizes: Sizes, setting: str):
    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig

    return BlockPluckEnv(BlocksConfig(setting=setting, obs_mode="dict", image_size=sizes.image_size,
                                      max_steps=sizes.max_steps))


def task_policy(name: str, env, checkpoint: Path | None = None):
    """``scripted`` (the noisy scripted controller), ``ppo`` or ``bc`` (from a checkpoint)."""
    from unisafe_jax.data.blocks import make_policy

    return make_policy(name, checkpoint, env)


class Pipeline(StageCache):
    """Cached block stages under ``out``; each method returns the stage record (``dir``, ``hash``,
    ``summary``) and keeps the stage's object in memory (``self.objects[name]``)."""

    rev = STAGE_REV

    def __init__(self, out: Path, sizes: Sizes, setting: str = "normal", policy: str = "scripted",
                 policy_checkpoint: Path | None = None, progress: bool = False, reach_overrides: dict | None = None):
        super().__init__(out, log=log)
        self.reach_overrides = dict(reach_overrides or {})   # further ReachabilityConfig fields (time_limit, ...)
        self.sizes = sizes
        self.setting = setting
        self.policy_name = policy
        self.policy_checkpoint = policy_checkpoint
        self.progress = progress
        self._env = None

    @property
    def env(self):
        if self._env is None:
            self._env = make_env(self.sizes, self.setting)
        return self._env

    def policy(self):
        return task_policy(self.policy_name, self.env, self.policy_checkpoint)


    # --- stages ---------------------------------------------------------------------------------

    def dataset(self, seed: int) -> dict:
        from experiments._plots_blocks import save_strip
        from unisafe_jax.data.blocks import collect_splits

        s = self.sizes
        ckpt = None if self.policy_checkpoint is None else str(Path(self.policy_checkpoint).resolve())
        num_safe = s.num_safe if "safeonly" in s.methods else 0     # only SafeOnly reads the success-only split
        cfg = {"setting": self.setting, "policy": self.policy_name, "checkpoint": ckpt, "seed": seed,
               "num_train": s.num_train, "num_calibration": s.num_calibration, "num_safe": num_safe,
               "max_steps": s.max_steps, "image_size": s.image_size, "batch": s.collect_batch,
               **({"num_id_eval": s.num_id_eval} if s.num_id_eval else {})}

        def fn(d):
            summary = collect_splits(self.env, self.policy(), jax.random.PRNGKey(seed), d,
                                     {"train": s.num_train, "calibration": s.num_calibration, "safe_only": num_safe,
                                      "id_eval": s.num_id_eval},
                                     s.collect_batch, meta_extra={"policy": self.policy_name}, strip=save_strip)
            return {k: v for k, v in summary.items() if k != "config"}, None
        return self._stage(f"dataset_{self.setting}_{self.policy_name}_s{seed}", cfg, fn)

    def world_model(self, data: dict, seed: int, split: str = "train") -> dict:
        from unisafe_jax.data.splits import stratified_holdout
        from unisafe_jax.data.trajectories import load_trajectories
        from unisafe_jax.world_model import (
            WorldModel,
            evaluate_model,
            fit,
            train_preset,
            world_model_preset,
        )

        s = self.sizes
        config = world_model_preset(s.wm_preset, _obs_spec(s.image_size), 7, **dict(s.wm_overrides))
        tcfg = train_preset(s.wm_preset, **({"steps": s.wm_steps} if s.wm_steps is not None else {}),
                            **({"batch_size": s.wm_batch} if s.wm_batch is not None else {}))
        if s.stage_preset == "smoke":
            tcfg = dataclasses.replace(tcfg, seq_len=min(tcfg.seq_len, 8))
        key_cfg = {"data": data["hash"], "split": split, "seed": seed, "model": _key_of(config),
                   "train": {k: v for k, v in _key_of(tcfg).items() if k not in ("chunk", "checkpoint_every")}}

        def fn(d):
            traj = load_trajectories(Path(data["dir"]) / split)
            if split == "train":      # failure head scored on held-out trajectories with both outcomes
                train, held = stratified_holdout(traj, 0.1)
                source = f"stratified {held.num} of train (held out of training)"
            else:                     # SafeOnly: no failures to score; the calibration split instead
                train, held = traj, load_trajectories(Path(data["dir"]) / "calibration")
                source = "calibration split"
            key = jax.random.PRNGKey(seed)
            wm = fit(config, tcfg, key, train, workdir=d, progress=self.progress)
            ev = evaluate_model(wm, held, jax.random.fold_in(key, 1))
            from experiments._plots_blocks import world_model_strip
            world_model_strip(d / "open_loop.png", wm, held, jax.random.fold_in(key, 2))
            summary = {**{k: ev[k] for k in ("failure_accuracy", "failure_balanced_accuracy", "recon_mse")},
                       "imagination_mse": ev["imagination_mse"], "train_steps": wm.metrics["train_steps"],
                       "steps_per_second": wm.metrics["steps_per_second"], "eval_split": source,
                       "train_trajectories": int(train.num)}
            wm = dataclasses.replace(wm, metrics=summary)
            wm.save(d / "model")
            return summary, wm
        return self._stage(f"world_model_{split}_{Path(data['dir']).name}{overrides_tag(s.wm_overrides)}", key_cfg, fn,
                           load=lambda d: WorldModel.load(d / "model"))

    def uncertainty(self, wm: dict, data: dict, method: str, seed: int, split: str = "train",
                    base: dict | None = None, overrides: dict | None = None) -> dict:
        """A calibrated score. Ensemble scores other than ``base``'s reuse ``base``'s trained ensemble
        (one ensemble on ``deter_{t+1}``, scored and calibrated each way); the rest train their own."""
        from unisafe_jax.data.trajectories import load_trajectories
        from unisafe_jax.uncertainty import (
            Uncertainty,
            calibrate,
            encode_split,
            evaluate_ood,
            fit,
            uncertainty_preset,
        )

        s = self.sizes
        config = uncertainty_preset(s.stage_preset, method=method, steps=s.uq_steps, alpha_cal=s.alpha_cal,
                                    alpha_trans=s.alpha_trans, calibration_window=s.calibration_window,
                                    **(overrides or {}))
        key_cfg = {"wm": wm["hash"], "data": data["hash"], "split": split, "seed": seed, "config": _key_of(config),
                   "base": base["hash"] if base else None}
        model = self.obj(wm)

        def fn(d):
            dd = Path(data["dir"])
            cal, id_eval = calibration_split(data, success_only=split == "safe_only")
            if base is not None:
                b = self.obj(base)
                u = dataclasses.replace(b, method=method, epsilon_hat=None, arrays={},
                                        report={**b.report, "method": method, "ensemble_from": base["name"]})
                u = calibrate(u, encode_split(model, cal), config.alpha_trans, config.alpha_cal, config.score_batch,
                              window=config.calibration_window)
                ev = evaluate_ood(u, encode_split(model, id_eval), None, config.band_y, config.alpha_trans,
                                  config.score_batch)
                ev.pop("arrays", None)
                u = dataclasses.replace(u, report={**u.report, **ev, "fpr_id": ev["id_eval"]["fpr_id"]})
            else:
                u = fit(config, jax.random.PRNGKey(seed), model, load_trajectories(dd / split), cal, id_eval=id_eval,
                        workdir=d, progress=self.progress)
            u.save(d)
            return {"epsilon_hat": u.epsilon_hat, "score_scale": u.score_scale,
                    "fpr_id": u.report.get("fpr_id")}, u
        return self._stage(f"uncertainty_{method}_{wm['name']}", key_cfg, fn,
                           load=lambda d: Uncertainty.load(d, world_model=model))

    def reach_config(self, variant: str):
        """The value stage's :class:`~unisafe_jax.reachability.api.ReachabilityConfig`: SAC on the 6
        end-effector dimensions at the authors' bound, the sizes' update budget, ``reach_overrides``."""
        from unisafe_jax.reachability import api as R

        return R.ReachabilityConfig(variant=variant, solver="sac", preset=self.sizes.stage_preset,
                                    updates=self.sizes.reach_updates, action_dims=FALLBACK_DIMS,
                                    max_action=MAX_ACTION, **self.reach_overrides)

    def reachability(self, wm: dict, data: dict, variant: str, seed: int, uq: dict | None = None,
                     split: str = "train", tag: str = "") -> dict:
        from unisafe_jax.data.trajectories import load_trajectories
        from unisafe_jax.reachability import api as R
        from unisafe_jax.reachability.imagination import pool_from_encoded

        config = self.reach_config(variant)
        # the resolved SAC config too, so a change of the solver's defaults (e.g. its target action) retrains
        key_cfg = {"wm": wm["hash"], "uq": uq["hash"] if uq else None, "seed": seed, "split": split,
                   "data": data["hash"], "config": _key_of(config),
                   "solver": _key_of(R.resolve_solver(config, False, FALLBACK_DIMS)[1])}
        model = self.obj(wm)
        u = self.obj(uq) if uq is not None else None

        def fn(d):
            key = jax.random.PRNGKey(seed)
            dd = Path(data["dir"])
            traj = load_trajectories(dd / split)
            enc = model.encode(traj, jax.random.fold_in(key, 4))
            starts = pool_from_encoded(enc, traj.valid_mask(), action=traj.action)   # held gripper commands
            extra = {}
            if get_variant_conservative(variant):
                extra = dict(dataset=R.offline_transitions(enc, traj, discrete=False, action_dims=FALLBACK_DIMS),
                             calibration=load_trajectories(dd / "calibration"))
            value = R.fit(config, jax.random.fold_in(key, 2), model, u, starts, discrete=False, workdir=d,
                          progress=self.progress, **extra)
            value.save(d)
            m = value.metrics
            return {k: m.get(k) for k in ("updates", "updates_per_second", "imagined_transitions_per_second",
                                          "epsilon", "seconds", "delta_source")} | {"delta": value.delta}, value
        method = u.method if u is not None else "none"
        return self._stage(f"reach_{variant}{tag}_{method}_{wm['name']}", key_cfg, fn,
                           load=lambda d: R.SafetyValue.load(d))



def calibration_parts(calibration, success_only: bool = False, id_fraction: float = 0.2, seed: int = 0):
    """(trajectories that calibrate epsilon_hat, held-out ID trajectories for its false-positive rate):
    one seeded split of the calibration split, the same for every score. ``success_only`` (SafeOnly,
    whose ID is the successful data it was trained on): trajectories without a failure label only."""
    idx = np.arange(calibration.num)
    if success_only:
        idx = idx[~np.any((np.asarray(calibration.label) < 0) & calibration.valid_mask(), axis=1)]
    if idx.size < 2:
        raise ValueError(f"calibration split: {idx.size} usable trajectories (success_only={success_only}); need >= 2")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(idx)
    k = max(1, int(round(id_fraction * idx.size)))
    return calibration.select(np.sort(perm[k:])), calibration.select(np.sort(perm[:k]))


def calibration_split(data: dict, success_only: bool = False):
    """(trajectories eps_hat calibrates on, held-out ID trajectories): with an ``id_eval`` split, the
    whole calibration split (the paper's N) and id_eval; else :func:`calibration_parts` (80 / 20)."""
    from unisafe_jax.data.trajectories import load_trajectories

    d = Path(data["dir"])
    if (d / "id_eval").is_dir():
        cal = load_trajectories(d / "calibration")
        if success_only:
            cal = cal.select(np.nonzero(~np.any((np.asarray(cal.label) < 0) & cal.valid_mask(), axis=1))[0])
        return cal, id_eval_trajectories(data, success_only)[0]
    return calibration_parts(load_trajectories(d / "calibration"), success_only=success_only)


def id_eval_trajectories(data: dict, success_only: bool = False):
    """(held-out ID trajectories, a line saying where they come from): the dataset's ``id_eval``
    split when it has one (eps_hat then calibrates on every calibration trajectory), else the
    trajectories :func:`calibration_parts` holds out of the calibration split."""
    from unisafe_jax.data.trajectories import load_trajectories

    d = Path(data["dir"])
    if (d / "id_eval").is_dir():
        held = load_trajectories(d / "id_eval")
        if success_only:
            held = held.select(np.nonzero(~np.any((np.asarray(held.label) < 0) & held.valid_mask(), axis=1))[0])
        return held, f"id_eval split ({held.num} trajectories)"
    _, held = calibration_parts(load_trajectories(d / "calibration"), success_only=success_only)
    return held, f"{held.num} trajectories held out of the calibration split"


def get_variant_conservative(variant: str) -> bool:
    from unisafe_jax.reachability.conservative import get_variant

    return bool(get_variant(variant).conservative)
