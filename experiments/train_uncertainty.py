"""Train one uncertainty method on frozen world-model latents, calibrate its OOD threshold.

    python -m experiments.train_uncertainty --world-model WM_DIR --data DATA_DIR --method jrd \
        --preset paper --out OUT

``DATA_DIR`` holds trajectory datasets ``train/`` and ``calibration/`` (and ``ood_eval/`` for the
Dubins OOD-only setting). Steps: encode every split with the frozen world model (cached in
``OUT/latents.npz``; pass ``--latents FILE`` to reuse one, e.g. from another method's run), build
transitions ``(concat(feat_t, a_t) -> deter_{t+1})`` masked at episode ends, train the method on
the train split, score every calibration transition, calibrate ``epsilon_hat`` (trajectory-level,
class-conditional conformal) on the calibration trajectories minus a held-out ``--id-eval-fraction``
of them, and on ``ood_eval`` report AUROC / TPR of band-entering transitions vs the held-out ID
transitions and the ID false-positive rate at ``epsilon_hat``. Writes ``OUT/params/``,
``OUT/uncertainty.json`` and ``OUT/scores.npz``.

Methods: jrd (log max(JRD, 1e-6)), jrd_abs (log |JRD|, what the authors' code computes), pairwise_cs
(log smooth-min of the members' pairwise Cauchy-Schwarz divergences: JRD without its ceiling), total
(variance of member means; add ``--unit-variance`` for the paper's MSE-trained ensemble),
max_aleatoric, density_z, density_za (spline flows), ensemble_rssm (world model's K prior heads).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, override, select_preset
from unisafe_jax.io import atomic_save_npz, device_info, write_json
from unisafe_jax.metrics import auroc
from unisafe_jax.uncertainty import (ENSEMBLE_METHODS, METHODS, EnsembleConfig, FlowConfig, calibrate_threshold,
                                     make_uncertainty_fn, save_ensemble, save_flow, train_ensemble, train_flow)
from unisafe_jax.uncertainty.latents import flat_valid, transition_pairs

PRESETS = {
    "smoke": dict(ensemble=dict(num_steps=50, chunk_steps=25, batch_size=64, lr=1e-3),
                  flow=dict(num_steps=50, chunk_steps=25, batch_size=64, hidden=32, num_layers=2),
                  hidden_mults=(1, 1, 1, 1), encode_batch=16, score_batch=4096),
    "quick": dict(ensemble=dict(num_steps=3000, chunk_steps=500, batch_size=256, lr=1e-3),
                  flow=dict(num_steps=3000, chunk_steps=500, batch_size=256, hidden=128, num_layers=4),
                  hidden_mults=(1, 2, 3, 1), encode_batch=32, score_batch=4096),
    "paper": dict(ensemble=dict(num_steps=30_000, chunk_steps=1000, batch_size=512, lr=3e-4),
                  flow=dict(num_steps=30_000, chunk_steps=1000, batch_size=512, hidden=512, num_layers=6),
                  hidden_mults=(1, 2, 3, 1), encode_batch=64, score_batch=16384),
}
SPLITS = ("train", "calibration", "ood_eval")


def encode_splits(world_model_dir: Path, data_dir: Path, batch_size: int, key, sample: bool) -> dict:
    """{split: dict(feat, deter, action, length, state)} for the splits present in ``data_dir``."""
    from unisafe_jax.data.trajectories import load_trajectories
    from unisafe_jax.world_model import encode_trajectories, load_world_model

    config, params = load_world_model(world_model_dir)
    out = {}
    for i, split in enumerate(SPLITS):
        if not (data_dir / split).is_dir():
            if split != "ood_eval":
                raise FileNotFoundError(f"{data_dir / split}: missing split (need train/ and calibration/)")
            continue
        traj = load_trajectories(data_dir / split)
        lat = encode_trajectories(params, config, traj, batch_size, jax.random.fold_in(key, i), sample=sample)
        out[split] = dict(feat=lat["feat"], deter=lat["deter"], action=np.asarray(traj.action),
                          length=np.asarray(traj.length), state=np.asarray(traj.state),
                          env=np.asarray(str(traj.meta.get("env", ""))))
    return out


def save_latents(path: Path, latents: dict) -> None:
    atomic_save_npz(path, **{f"{s}/{k}": v for s, d in latents.items() for k, v in d.items()})


def load_latents(path: Path) -> dict:
    out: dict = {}
    with np.load(path) as f:
        for name in f.files:
            split, key = name.split("/", 1)
            out.setdefault(split, {})[key] = f[name]
    for split in ("train", "calibration"):
        if split not in out:
            raise ValueError(f"{path}: no {split!r} latents")
    return out


def score_split(fn, lat: dict, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-transition scores (N, T-1) (NaN past the end) and transition counts (N,)."""
    inputs, _, mask = transition_pairs(lat["feat"], lat["deter"], lat["action"], lat["length"])
    f = lat["feat"].shape[-1]
    flat = inputs.reshape(-1, inputs.shape[-1])
    scores = np.empty(flat.shape[0], np.float32)
    for s in range(0, flat.shape[0], batch):
        chunk = flat[s:s + batch]
        scores[s:s + len(chunk)] = np.asarray(fn(chunk[:, :f], chunk[:, f:]))
    scores = scores.reshape(mask.shape)
    scores[~mask] = np.nan
    return scores, mask.sum(1)


def ood_transitions(lat: dict, band_y: float) -> tuple[np.ndarray, np.ndarray]:
    """(entering (N, T-1), in_band (N, T-1)) masks of ood_eval transitions (privileged state)."""
    y = np.abs(lat["state"][..., 1])
    valid = np.arange(y.shape[1] - 1)[None, :] < (lat["length"][:, None] - 1)
    in_band = (y[:, 1:] > band_y) & valid
    entering = in_band & (y[:, :-1] <= band_y)
    return entering, in_band


def main(argv=None):
    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--world-model", type=Path, default=None, help="world-model training directory")
    parser.add_argument("--data", type=Path, default=None, help="directory with train/, calibration/[, ood_eval/]")
    parser.add_argument("--latents", type=Path, default=None, help="reuse encoded latents (latents.npz of a run)")
    parser.add_argument("--method", choices=METHODS, required=True)
    parser.add_argument("--num-members", type=int, default=None, help="K (default: 10 for Dubins, else 5)")
    parser.add_argument("--steps", type=int, default=None, help="override training steps")
    parser.add_argument("--unit-variance", action="store_true",
                        help="train the ensemble by MSE (the paper's TotalUncertainty baseline; use with --method total)")
    parser.add_argument("--min-logvar", type=float, default=None,
                        help="ensemble log-variance floor in standardised target units (default -40: the authors' "
                             "log-std -20); a higher floor keeps JRD's cross terms from vanishing")
    parser.add_argument("--compute-dtype", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--alpha-trans", type=float, default=0.05)
    parser.add_argument("--alpha-cal", type=float, default=0.05)
    parser.add_argument("--id-eval-fraction", type=float, default=0.2,
                        help="calibration trajectories held out to measure the ID false-positive rate")
    parser.add_argument("--band-y", type=float, default=0.6, help="Dubins OOD bands |y| > band_y")
    parser.add_argument("--no-sample-posterior", action="store_true", help="encode with posterior means")
    parser.add_argument("--imagined-horizon", type=int, default=0,
                        help="also train the ensemble on H-step world-model imagination from posterior starts of "
                             "the training split, with the dataset's actions (0: posterior transitions only, as "
                             "the paper; needs --world-model)")
    parser.add_argument("--imagined-starts", type=int, default=20000, help="imagination starts (sampled)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.imagined_horizon:
        if args.imagined_horizon < 2:
            parser.error(f"--imagined-horizon must be 0 or >= 2, got {args.imagined_horizon}")
        if args.world_model is None:
            parser.error("--imagined-horizon needs --world-model")
        if args.method not in ENSEMBLE_METHODS:
            parser.error(f"--imagined-horizon trains an ensemble; method {args.method!r} has none")
    if args.min_logvar is not None:
        if args.method not in ENSEMBLE_METHODS:
            parser.error(f"--min-logvar sets an ensemble's variance floor; method {args.method!r} has none")
        if not args.min_logvar < EnsembleConfig.max_logvar:  # also rejects nan
            parser.error(f"--min-logvar must be below the ceiling {EnsembleConfig.max_logvar}, got {args.min_logvar}")
    p = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out)
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()

    if args.latents is not None:
        latents = load_latents(args.latents)
    else:
        if args.world_model is None or args.data is None:
            parser.error("give --world-model and --data (or --latents)")
        latents = encode_splits(args.world_model, args.data, p["encode_batch"], jax.random.fold_in(key, 0),
                                sample=not args.no_sample_posterior)
        save_latents(out / "latents.npz", latents)
    t_encode = time.perf_counter() - t0
    train = latents["train"]
    inputs, targets, mask = transition_pairs(train["feat"], train["deter"], train["action"], train["length"])
    f_dim, a_dim, d_out = train["feat"].shape[-1], train["action"].shape[-1], train["deter"].shape[-1]
    env = str(train.get("env", ""))
    k_train = jax.random.fold_in(key, 1)
    progress = not args.no_progress
    method = args.method
    train_metrics: dict = {}
    if method in ENSEMBLE_METHODS:
        k = args.num_members or (10 if env.startswith("dubins") else 5)
        config = override(EnsembleConfig(num_members=k, d_in=f_dim + a_dim, d_out=d_out,
                                         hidden_mults=p["hidden_mults"], compute_dtype=args.compute_dtype,
                                         unit_variance=args.unit_variance,
                                         **p["ensemble"]), num_steps=args.steps, min_logvar=args.min_logvar)
        x, y, m = inputs.reshape(-1, inputs.shape[-1]), targets.reshape(-1, d_out), mask.reshape(-1)
        if args.imagined_horizon:
            from unisafe_jax.uncertainty.imagined import imagined_pairs
            from unisafe_jax.world_model import load_world_model

            wm_config, wm_params = load_world_model(args.world_model)
            xi, yi = imagined_pairs(wm_params, wm_config, train["feat"], train["action"], train["length"],
                                    args.imagined_horizon, args.imagined_starts, jax.random.fold_in(key, 2))
            x, y, m = np.concatenate([x, xi]), np.concatenate([y, yi]), np.concatenate([m, np.ones(len(xi), bool)])
        params, train_metrics = train_ensemble(config, k_train, x, y, m,
                                               out_dir=out / "train_ensemble", progress=progress)
        if args.imagined_horizon:
            train_metrics = {**train_metrics, "imagined_pairs": int(len(xi)), "imagined_horizon": args.imagined_horizon}
        save_ensemble(out / "params", params, config)
    elif method in ("density_z", "density_za"):
        dim = f_dim if method == "density_z" else f_dim + a_dim
        config = override(FlowConfig(dim=dim, **p["flow"]), num_steps=args.steps)
        data = flat_valid(inputs[..., :dim], mask)
        params, train_metrics = train_flow(config, k_train, data, out_dir=out / "train_flow", progress=progress)
        save_flow(out / "params", params, config)
    else:  # ensemble_rssm: the heads were trained inside the world model
        from unisafe_jax.world_model import load_world_model

        if args.world_model is None:
            parser.error("--method ensemble_rssm needs --world-model")
        config, params = load_world_model(args.world_model)
    fn = make_uncertainty_fn(method, params, config)
    t_train = time.perf_counter() - t0 - t_encode

    # calibration split: calibrate on a part, hold out the rest as ID evaluation trajectories
    cal_scores, cal_len = score_split(fn, latents["calibration"], p["score_batch"])
    keep = cal_len >= 1
    idx = np.nonzero(keep)[0]
    rng = np.random.default_rng(args.seed)
    rng.shuffle(idx)
    n_eval = int(round(args.id_eval_fraction * idx.size))
    eval_idx, cal_idx = np.sort(idx[:n_eval]), np.sort(idx[n_eval:])
    eps, report = calibrate_threshold(cal_scores[cal_idx], cal_len[cal_idx], args.alpha_trans, args.alpha_cal)
    result = {"method": method, "epsilon_hat": eps, "calibration": report,
              "world_model": str(args.world_model) if args.world_model else None,
              "data": str(args.data) if args.data else None, "preset": args.preset, "seed": args.seed,
              "config": dataclasses.asdict(config) if method != "ensemble_rssm" else None,
              "train": {k: v for k, v in train_metrics.items() if k != "loss_per_chunk"},
              "num_train_pairs": int(mask.sum()), "device": device_info()}
    arrays = {"calibration_scores": cal_scores, "calibration_lengths": cal_len, "cal_idx": cal_idx,
              "eval_idx": eval_idx}
    if n_eval:
        from unisafe_jax.uncertainty.conformal import trajectory_scores

        id_scores = cal_scores[eval_idx][np.isfinite(cal_scores[eval_idx])]
        q_eval = trajectory_scores(cal_scores[eval_idx], cal_len[eval_idx], args.alpha_trans)
        result["id_eval"] = {"num_trajectories": int(n_eval), "num_transitions": int(id_scores.size),
                             "fpr_id": float(np.mean(id_scores > eps)),
                             "trajectory_fpr_id": float(np.mean(q_eval > eps))}
        if "ood_eval" in latents:
            ood_scores, _ = score_split(fn, latents["ood_eval"], p["score_batch"])
            entering, in_band = ood_transitions(latents["ood_eval"], args.band_y)
            s_enter, s_band = ood_scores[entering], ood_scores[in_band]
            result["ood_eval"] = {
                "num_entering": int(s_enter.size), "num_in_band": int(s_band.size),
                "auroc_ood": auroc(id_scores, s_enter), "tpr_ood": float(np.mean(s_enter > eps)),
                "fpr_id": result["id_eval"]["fpr_id"],
                "auroc_in_band": auroc(id_scores, s_band), "tpr_in_band": float(np.mean(s_band > eps))}
            arrays.update(ood_scores=ood_scores, ood_entering=entering, ood_in_band=in_band)
    # the headline figures also at the top level (auroc_ood, tpr_ood, fpr_id at epsilon_hat)
    for k in ("auroc_ood", "tpr_ood", "fpr_id"):
        src = result.get("ood_eval", {}) if k != "fpr_id" else result.get("id_eval", {})
        if k in src:
            result[k] = src[k]
    result["seconds"] = {"encode": t_encode, "train": t_train, "total": time.perf_counter() - t0}
    atomic_save_npz(out / "scores.npz", **arrays)
    write_json(out / "uncertainty.json", result)
    print({k: result[k] for k in ("method", "epsilon_hat")}, result.get("ood_eval", result.get("id_eval")))
    return result


if __name__ == "__main__":
    main()
