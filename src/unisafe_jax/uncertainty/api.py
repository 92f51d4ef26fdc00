"""The uncertainty stage as one function: ``fit(config, key, world_model, train, calibration) -> Uncertainty``.

Steps (paper §4.1-4.2): encode the splits with the frozen world model (posterior means for every
split the filter's latent must match; the train split is sampled only with ``sample_posterior``),
build latent transitions ``(concat(feat_t, a_t) -> deter_{t+1})`` masked at episode ends, train the
method on the train split, score every calibration transition and calibrate ``epsilon_hat``
(trajectory-level class-conditional conformal prediction) on **all** calibration trajectories,
record the method's ``score_scale`` (a robust spread of those ID scores, the unit of the
reachability margin's OOD term), then report the ID false-positive rate at ``epsilon_hat`` on a
held-out ID split and, given one, AUROC / TPR on OOD transitions (Dubins: entering the bands).

:class:`Uncertainty` holds the method's parameters and calibration, scores ``(feat, action)``, and
saves / loads itself; ensembles, spline flows and EnsembleRSSM sit behind the one interface
(:mod:`unisafe_jax.uncertainty.interface`). The encoded splits it works on are
:mod:`unisafe_jax.uncertainty.encoded`.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from unisafe_jax.uncertainty.encoded import EncodedSplit, _as_split, band_transitions, encode_split, score_split
from unisafe_jax.uncertainty.interface import ENSEMBLE_METHODS, METHODS


@dataclasses.dataclass(frozen=True)
class UncertaintyConfig:
    """Everything the uncertainty stage needs besides its data (frozen: hashable, a cache key)."""

    method: str = "jrd_abs"
    num_members: int | None = None            # K; None: 10 on Dubins data, else 5 (the paper's)
    steps: int = 3000
    chunk_steps: int = 500
    batch_size: int = 256
    lr: float = 1e-3
    hidden_mults: tuple[int, ...] = (1, 2, 3, 1)
    unit_variance: bool = False               # MSE-trained means (the paper's TotalUncertainty ensemble)
    min_logvar: float | None = None           # ensemble log-variance floor (None: the authors' -40)
    bootstrap: bool = False
    compute_dtype: str = "float32"
    flow_hidden: int = 128
    flow_layers: int = 4
    imagined_horizon: int = 0                 # > 1: also train on world-model imagination (opt-in)
    imagined_starts: int = 20000
    sample_posterior: bool = False            # train split on posterior samples (calibration: means)
    alpha_trans: float = 0.05
    alpha_cal: float = 0.05
    calibration_window: int = 1               # > 1: calibrate on the max of u over each W-step window
                                              # (conformal.window_max; 1: the paper's per-transition score)
    id_eval_fraction: float = 0.2             # without an id_eval split: calibration held out for the ID FPR
    encode_batch: int = 32
    score_batch: int = 4096
    band_y: float = 0.6                       # Dubins OOD-only bands |y| > band_y (OOD evaluation)

    def __post_init__(self):
        from unisafe_jax.uncertainty.ensemble import EnsembleConfig

        if self.method not in METHODS:
            raise ValueError(f"unknown uncertainty method {self.method!r}; choose one of {list(METHODS)}")
        if min(self.steps + 1, self.chunk_steps, self.batch_size, self.encode_batch, self.score_batch) < 1:
            raise ValueError("UncertaintyConfig: steps must be >= 0 and chunk_steps, batch sizes >= 1")
        if self.num_members is not None and self.num_members < 1:
            raise ValueError(f"num_members must be >= 1, got {self.num_members}")
        if self.imagined_horizon and (self.imagined_horizon < 2 or self.method not in ENSEMBLE_METHODS):
            raise ValueError(f"imagined_horizon must be 0, or >= 2 with an ensemble method; got "
                             f"{self.imagined_horizon} with {self.method!r}")
        if self.min_logvar is not None:
            if self.method not in ENSEMBLE_METHODS:
                raise ValueError(f"min_logvar sets an ensemble's variance floor; method {self.method!r} has none")
            if not self.min_logvar < EnsembleConfig.max_logvar:  # also rejects nan
                raise ValueError(f"min_logvar must be below the ceiling {EnsembleConfig.max_logvar}, got {self.min_logvar}")
        if not 0.0 <= self.id_eval_fraction < 1.0:
            raise ValueError(f"id_eval_fraction must be in [0, 1), got {self.id_eval_fraction}")
        if int(self.calibration_window) != self.calibration_window or self.calibration_window < 1:
            raise ValueError(f"calibration_window must be an integer >= 1, got {self.calibration_window}")


PRESETS = {
    "smoke": UncertaintyConfig(steps=50, chunk_steps=25, batch_size=64, lr=1e-3, hidden_mults=(1, 1, 1, 1),
                               flow_hidden=32, flow_layers=2, encode_batch=16),
    # quick: members d -> d -> d -> d -> d -> 2 d_out (the authors' d -> d -> 2d -> 3d -> d -> 2 d_out costs 2.4x
    # the FLOPs at the quick Dubins sizes, d = 147, d_out = 128); a departure for CPU time, as the ensemble also
    # runs once per imagined step in UNISafe's DDQN (Dubins) and SAC (block plucking) training
    "quick": UncertaintyConfig(steps=3000, chunk_steps=500, batch_size=256, lr=1e-3, hidden_mults=(1, 1, 1, 1),
                               flow_hidden=128, flow_layers=4),
    "paper": UncertaintyConfig(steps=30_000, chunk_steps=1000, batch_size=512, lr=3e-4, flow_hidden=512,
                               flow_layers=6, encode_batch=64, score_batch=16384),
}


def uncertainty_preset(name: str, **overrides) -> UncertaintyConfig:
    """Preset ``smoke`` | ``quick`` | ``paper`` with fields replaced (``None`` values are ignored)."""
    from unisafe_jax.cli import select_preset

    cfg = select_preset(PRESETS, name, "uncertainty preset")
    return dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


# --- the result ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """A trained, calibrated uncertainty method: ``u = score(feat (B, F), action (B, A)) -> (B,)``.

    ``params`` / ``model_config``: the ensemble's, the flow's, or (EnsembleRSSM) the world model's;
    ``epsilon_hat``: the conformal threshold (None before calibration or when N is too small);
    ``score_scale``: robust spread of the ID calibration scores; ``report``: what uncertainty.json
    holds; ``arrays``: calibration / evaluation scores (saved as scores.npz)."""

    method: str
    params: Any
    model_config: Any
    epsilon_hat: float | None = None
    score_scale: float = 1.0
    report: dict = dataclasses.field(default_factory=dict)
    arrays: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def pure(self):
        """``(params, z (B, F), a (B, A)) -> (B,)`` with the parameters traced (for jit / vmap)."""
        from unisafe_jax.uncertainty.interface import uncertainty_pure

        return uncertainty_pure(self.method, self.model_config)

    def score(self, feat, action):
        """Jitted scores of transitions: feat (B, F), action (B, A) -> (B,)."""
        import chex

        from unisafe_jax.uncertainty.interface import make_uncertainty_fn

        chex.assert_rank([feat, action], 2)
        chex.assert_equal_shape_prefix([feat, action], 1)

        return make_uncertainty_fn(self.method, self.params, self.model_config)(feat, action)

    def score_all_actions(self, feat, actions, batch: int | None = 2048):
        """Every candidate action for every latent: feat (B, F), actions (nA, A) -> (B, nA).

        ``batch`` latents per compiled call (the last chunk padded, so one compilation serves any B;
        None: all B at once). The one-shot call's working memory grows with B x nA x K x width: for the
        Dubins pipeline's ensemble (K = 10, d_in 547) on the paper's 20 808-state evaluation grid x 3
        actions, XLA's CPU program needs 25.1 GiB of temporaries (more than a 24-GiB machine has) against
        2.5 GiB per 2048-latent chunk; with K = 5, peak RSS 8.7 GiB in one call against 2.2 GiB in
        4096-latent chunks (43 / 37 s on 2 cores). On a GPU the first call's compilation is mostly XLA's
        GEMM autotuning, which grows with the chunk: on an H100 the same grid's first call takes ~19 s in
        2048-latent chunks, 7 s in 512, 117 s for the members' one-shot matmuls, then 83-97 ms warm
        (``benchmarks.bench_grid_uncertainty``); chunk sizes differ in the scores' last digits."""
        import chex
        import jax.numpy as jnp

        from unisafe_jax.uncertainty.interface import apply_in_chunks, make_uncertainty_fn_all_actions

        chex.assert_rank([feat, actions], 2)
        fn = make_uncertainty_fn_all_actions(self.method, self.params, self.model_config)
        if batch is None:
            return fn(feat, actions)
        return apply_in_chunks(lambda f: fn(f, actions), jnp.asarray(feat), batch=batch)   # checks batch

    def fast(self) -> "Uncertainty":
        """Ensembles in their padded-bf16 inference form (GPU speed; epsilon_hat stays float32's)."""
        if self.method not in ENSEMBLE_METHODS:
            return self
        from unisafe_jax.uncertainty.ensemble import fast_inference

        params, config = fast_inference(self.params, self.model_config)
        return dataclasses.replace(self, params=params, model_config=config)

    def save(self, directory) -> Path:
        """``directory/params/`` (ensemble or flow; EnsembleRSSM: none, it is the world model's),
        ``uncertainty.json`` (method, epsilon_hat, score_scale, report) and ``scores.npz``."""
        from unisafe_jax.io import atomic_save_npz, write_json
        from unisafe_jax.uncertainty.ensemble import save_ensemble
        from unisafe_jax.uncertainty.flows import save_flow

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        if self.method in ENSEMBLE_METHODS:
            save_ensemble(d / "params", self.params, self.model_config)
        elif self.method in ("density_z", "density_za"):
            save_flow(d / "params", self.params, self.model_config)
        if self.arrays:
            atomic_save_npz(d / "scores.npz", **self.arrays)
        write_json(d / "uncertainty.json", {**self.report, "method": self.method, "epsilon_hat": self.epsilon_hat,
                                            "score_scale": self.score_scale})
        return d

    @classmethod
    def load(cls, directory, world_model=None) -> "Uncertainty":
        """What :meth:`save` (or ``experiments.train_uncertainty``) wrote. EnsembleRSSM needs the
        world model (a :class:`~unisafe_jax.world_model.api.WorldModel` or its directory; default:
        the one recorded in the run)."""
        from unisafe_jax.uncertainty.interface import load_uncertainty_params

        wm_dir = world_model if world_model is None or isinstance(world_model, (str, Path)) else None
        run = load_uncertainty_params(directory, wm_dir)
        params, config = run["params"], run["config"]
        if run["method"] == "ensemble_rssm" and world_model is not None and wm_dir is None:
            params, config = world_model.params, world_model.config
        return cls(method=run["method"], params=params, model_config=config, epsilon_hat=run["epsilon_hat"],
                   score_scale=run["score_scale"], report=run["report"])


# --- stage functions ----------------------------------------------------------------------------

def train_method(config: UncertaintyConfig, key, train: EncodedSplit, world_model=None, workdir=None,
                 progress: bool = True) -> tuple[Any, Any, dict]:
    """Train ``config.method`` on the train split's transitions -> (params, model config, metrics)."""
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig, train_ensemble
    from unisafe_jax.uncertainty.flows import FlowConfig, train_flow
    from unisafe_jax.uncertainty.latents import flat_valid, transition_pairs

    inputs, targets, mask = transition_pairs(train.feat, train.deter, train.action, train.length)
    f_dim, a_dim, d_out = train.feat.shape[-1], train.action.shape[-1], train.deter.shape[-1]
    method = config.method
    wd = None if workdir is None else Path(workdir)
    if method in ENSEMBLE_METHODS:
        k = config.num_members or (10 if train.env.startswith("dubins") else 5)
        ecfg = EnsembleConfig(num_members=k, d_in=f_dim + a_dim, d_out=d_out, hidden_mults=tuple(config.hidden_mults),
                              compute_dtype=config.compute_dtype, unit_variance=config.unit_variance,
                              bootstrap=config.bootstrap, num_steps=config.steps, chunk_steps=config.chunk_steps,
                              batch_size=config.batch_size, lr=config.lr,
                              **({} if config.min_logvar is None else {"min_logvar": config.min_logvar}))
        x, y, m = inputs.reshape(-1, inputs.shape[-1]), targets.reshape(-1, d_out), mask.reshape(-1)
        extra = {}
        if config.imagined_horizon:
            from unisafe_jax.uncertainty.imagined import imagined_pairs

            if world_model is None:
                raise ValueError("imagined_horizon needs the world model")
            xi, yi = imagined_pairs(world_model.params, world_model.config, train.feat, train.action, train.length,
                                    config.imagined_horizon, config.imagined_starts, jax.random.fold_in(key, 2))
            x, y, m = np.concatenate([x, xi]), np.concatenate([y, yi]), np.concatenate([m, np.ones(len(xi), bool)])
            extra = {"imagined_pairs": int(len(xi)), "imagined_horizon": config.imagined_horizon}
        params, metrics = train_ensemble(ecfg, jax.random.fold_in(key, 1), x, y, m,
                                         out_dir=None if wd is None else wd / "train_ensemble", progress=progress)
        return params, ecfg, {**metrics, **extra}
    if method in ("density_z", "density_za"):
        dim = f_dim if method == "density_z" else f_dim + a_dim
        fcfg = FlowConfig(dim=dim, num_steps=config.steps, chunk_steps=config.chunk_steps, batch_size=config.batch_size,
                          hidden=config.flow_hidden, num_layers=config.flow_layers)
        params, metrics = train_flow(fcfg, jax.random.fold_in(key, 1), flat_valid(inputs[..., :dim], mask),
                                     out_dir=None if wd is None else wd / "train_flow", progress=progress)
        return params, fcfg, metrics
    if world_model is None:
        raise ValueError("ensemble_rssm scores with the world model's prior heads: pass the world model")
    if getattr(world_model.config, "ensemble_heads", 0) <= 0:
        raise ValueError("ensemble_rssm needs a world model trained with ensemble_heads > 0")
    return world_model.params, world_model.config, {}


def calibrate(uncertainty: Uncertainty, calibration: EncodedSplit, alpha_trans: float = 0.05,
              alpha_cal: float = 0.05, batch: int = 4096, holdout: np.ndarray | None = None,
              window: int = 1) -> Uncertainty:
    """Conformal ``epsilon_hat`` and ``score_scale`` on the calibration split (all trajectories but
    the ``holdout`` indices) -> a calibrated copy; its report holds the conformal report.
    ``window``: calibrate on the max of u over each ``window``-step window
    (:func:`unisafe_jax.uncertainty.conformal.calibrate_threshold`; 1: the paper's)."""
    from unisafe_jax.reachability.bellman import score_scale
    from unisafe_jax.uncertainty.conformal import calibrate_threshold

    fn = lambda z, a: uncertainty.score(z, a)
    scores, lengths = score_split(fn, calibration, batch)
    idx = np.nonzero(lengths >= 1)[0]
    if holdout is not None:
        idx = np.setdiff1d(idx, holdout)
    eps, report = calibrate_threshold(scores[idx], lengths[idx], alpha_trans, alpha_cal, window)
    flat = scores[idx]
    scale = score_scale(flat[np.isfinite(flat)])
    rep = {**uncertainty.report, "calibration": report, "calibration_trajectories": int(idx.size)}
    arrays = {**uncertainty.arrays, "calibration_scores": scores, "calibration_lengths": lengths, "cal_idx": idx}
    return dataclasses.replace(uncertainty, epsilon_hat=eps, score_scale=scale, report=rep, arrays=arrays)


def evaluate_ood(uncertainty: Uncertainty, id_eval: EncodedSplit | tuple, ood_eval: EncodedSplit | None = None,
                 band_y: float = 0.6, alpha_trans: float = 0.05, batch: int = 4096) -> dict:
    """ID false-positive rate at epsilon_hat on held-out ID trajectories (``id_eval``: a split, or
    precomputed ``(scores (N, T-1), lengths (N,))``) and, with ``ood_eval`` (Dubins bands), AUROC /
    TPR of band-entering and in-band transitions against the ID ones. ``trajectory_fpr_id`` scores each
    trajectory as eps_hat's calibration did (the window its report records, 1 if none)."""
    from unisafe_jax.metrics import auroc
    from unisafe_jax.uncertainty.conformal import trajectory_scores, window_max

    eps = uncertainty.epsilon_hat
    if eps is None:
        raise ValueError("evaluate_ood needs a calibrated uncertainty (epsilon_hat is None)")
    fn = lambda z, a: uncertainty.score(z, a)
    sc, ln = id_eval if isinstance(id_eval, tuple) else score_split(fn, id_eval, batch)
    keep = ln >= 1
    ids = sc[keep][np.isfinite(sc[keep])]
    # the trajectory score of eps_hat's own calibration (its window, recorded by ``calibrate``)
    window = int((uncertainty.report.get("calibration") or {}).get("window", 1))
    q = trajectory_scores(window_max(sc[keep], ln[keep], window) if window > 1 else sc[keep], ln[keep], alpha_trans)
    out = {"id_eval": {"num_trajectories": int(keep.sum()), "num_transitions": int(ids.size),
                       "fpr_id": float(np.mean(ids > eps)), "trajectory_fpr_id": float(np.mean(q > eps))},
           "arrays": {"id_eval_scores": sc, "id_eval_lengths": ln}}
    if ood_eval is not None:
        ood, _ = score_split(fn, ood_eval, batch)
        entering, in_band = band_transitions(ood_eval, band_y)
        s_enter, s_band = ood[entering], ood[in_band]
        out["ood_eval"] = {"num_entering": int(s_enter.size), "num_in_band": int(s_band.size),
                           "auroc_ood": auroc(ids, s_enter), "tpr_ood": float(np.mean(s_enter > eps)),
                           "fpr_id": out["id_eval"]["fpr_id"], "auroc_in_band": auroc(ids, s_band),
                           "tpr_in_band": float(np.mean(s_band > eps))}
        out["arrays"].update(ood_scores=ood, ood_entering=entering, ood_in_band=in_band)
    return out


def fit(config: UncertaintyConfig, key, world_model, train, calibration, *, id_eval=None, ood_eval=None,
        workdir=None, progress: bool = True) -> Uncertainty:
    """The whole stage (module docstring) -> a calibrated :class:`Uncertainty`.

    ``train`` / ``calibration`` / ``id_eval`` / ``ood_eval``: Trajectories (encoded here with
    ``world_model``) or :class:`EncodedSplit`. Without ``id_eval`` a seeded ``id_eval_fraction`` of
    the calibration trajectories is held out for the ID false-positive rate (and N shrinks;
    recorded). ``workdir``: resumable training checkpoints."""
    from unisafe_jax.io import device_info

    t0 = time.perf_counter()
    eb = config.encode_batch
    train = _as_split(train, world_model, jax.random.fold_in(key, 0), config.sample_posterior, eb)
    calibration = _as_split(calibration, world_model, jax.random.fold_in(key, 10), False, eb)
    id_eval = _as_split(id_eval, world_model, jax.random.fold_in(key, 11), False, eb)
    ood_eval = _as_split(ood_eval, world_model, jax.random.fold_in(key, 12), False, eb)
    t_encode = time.perf_counter() - t0
    params, model_config, metrics = train_method(config, key, train, world_model, workdir, progress)
    t_train = time.perf_counter() - t0 - t_encode
    from unisafe_jax.uncertainty.latents import transition_pairs

    n_pairs = int(transition_pairs(train.feat, train.deter, train.action, train.length)[2].sum())
    report = {"method": config.method, "config": dataclasses.asdict(model_config) if config.method != "ensemble_rssm"
              else None, "stage_config": dataclasses.asdict(config),
              "train": {k: v for k, v in metrics.items() if k != "loss_per_chunk"}, "num_train_pairs": n_pairs,
              "latents": "posterior means" + (" (train: posterior samples)" if config.sample_posterior else ""),
              "device": device_info()}
    u = Uncertainty(method=config.method, params=params, model_config=model_config, report=report)
    holdout, id_scores, id_source = None, None, "id_eval split"
    if id_eval is None:
        idx = np.arange(calibration.num)
        rng = np.random.default_rng(int(jax.random.randint(jax.random.fold_in(key, 3), (), 0, 2 ** 31 - 1)))
        rng.shuffle(idx)
        holdout = np.sort(idx[:int(round(config.id_eval_fraction * idx.size))])
        id_source = f"{holdout.size} trajectories held out of calibration (no id_eval split)"
    u = calibrate(u, calibration, config.alpha_trans, config.alpha_cal, config.score_batch, holdout,
                  config.calibration_window)
    rep = dict(u.report)
    arrays = dict(u.arrays)
    if holdout is not None and holdout.size:
        id_scores = (arrays["calibration_scores"][holdout], arrays["calibration_lengths"][holdout])
    if id_eval is not None or id_scores is not None:
        ev = evaluate_ood(u, id_eval if id_eval is not None else id_scores, ood_eval, config.band_y,
                          config.alpha_trans, config.score_batch)
        arrays.update(ev.pop("arrays"))
        ev["id_eval"]["source"] = id_source
        rep.update(ev)
        rep["fpr_id"] = ev["id_eval"]["fpr_id"]
        for k in ("auroc_ood", "tpr_ood"):
            if "ood_eval" in ev:
                rep[k] = ev["ood_eval"][k]
    rep["seconds"] = {"encode": t_encode, "train": t_train, "total": time.perf_counter() - t0}
    return dataclasses.replace(u, report=rep, arrays=arrays)


__all__ = ["UncertaintyConfig", "PRESETS", "uncertainty_preset", "Uncertainty", "train_method", "calibrate",
           "evaluate_ood", "fit"]
