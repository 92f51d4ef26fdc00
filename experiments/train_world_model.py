"""Train the latent world model (Dreamer RSSM + failure-margin head) on an offline dataset.

    python -m experiments.train_world_model --data DATA_DIR --preset {smoke,quick,paper} --out WM_DIR

DATA_DIR holds ``train/`` and (optionally) ``calibration/`` Trajectories (experiments.dubins_dataset
or experiments.blocks_dataset); held-out metrics use ``calibration/`` when it holds failures,
else a seeded hold-out of ``--eval-fraction`` of ``train/`` stratified on failure trajectories and
left out of training (the Dubins calibration split is expert-only: no failures to score);
``--eval-split`` forces either. WM_DIR receives the resumable training run (config.json,
checkpoints/, metrics.jsonl; rerunning the same command resumes), ``world_model.json`` (held-out
failure accuracy / balanced accuracy, recon_mse, per-step 20-step imagination_mse, train_steps,
steps_per_second, device) and ``open_loop.png`` (true / reconstructed / imagined frames).
Load the model later with ``unisafe_jax.world_model.load_world_model(WM_DIR)``.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir
from unisafe_jax.data.trajectories import load_trajectories
from unisafe_jax.io import device_info, write_json
from unisafe_jax.world_model import (evaluate_world_model, obs_spec_from_trajectories, open_loop_frames,
                                     train_preset, train_world_model, world_model_preset)
from unisafe_jax.world_model.model import failure_class_weights

# held-out trajectories evaluated per preset (None: all)
MAX_EVAL = {"smoke": 8, "quick": 100, "paper": None}


def _has_both_classes(traj) -> bool:
    lab = np.asarray(traj.label)[traj.valid_mask()]
    return bool(np.any(lab < 0) and np.any(lab > 0))


def _holdout(train, eval_fraction: float, seed: int = 0):
    """Seeded hold-out of ``eval_fraction`` of the train trajectories, stratified on whether a
    trajectory contains a failure (so the failure metrics have both classes) -> (train, held)."""
    fails = np.any((np.asarray(train.label) < 0) & train.valid_mask(), axis=1)
    rng = np.random.default_rng(seed)
    held = []
    for group in (np.flatnonzero(fails), np.flatnonzero(~fails)):
        k = int(round(eval_fraction * group.size))
        if group.size > 1:
            k = min(max(k, 1), group.size - 1)  # at least one held out, one kept, where there are two
        held.append(rng.choice(group, k, replace=False) if k > 0 else group[:0])
    held = np.sort(np.concatenate(held))
    if held.size == 0 or held.size >= train.num:
        raise ValueError(f"--eval-fraction {eval_fraction} of {train.num} train trajectories holds out "
                         f"{held.size}: need at least one held out and one left to train on")
    keep = np.setdiff1d(np.arange(train.num), held)
    return train.select(keep), train.select(held)


def _split(data: Path, eval_fraction: float, max_eval: int | None, eval_split: str = "auto"):
    """(train, held-out, description). ``eval_split``: ``calibration`` (the calibration split),
    ``train`` (a stratified hold-out of train, see :func:`_holdout`) or ``auto``: calibration when
    it holds both safe and failure steps (else its failure balanced accuracy is undefined; the
    Dubins calibration split is expert-only), otherwise a hold-out of train when train has both,
    otherwise calibration."""
    if eval_split not in ("auto", "calibration", "train"):
        raise ValueError(f"eval_split must be auto, calibration or train, got {eval_split!r}")
    train = load_trajectories(data / "train")
    has_cal = (data / "calibration").exists()
    if eval_split == "calibration" and not has_cal:
        raise FileNotFoundError(f"{data / 'calibration'}: missing (asked for --eval-split calibration)")
    held, source = None, "calibration"
    if has_cal and eval_split != "train":
        held = load_trajectories(data / "calibration")
        if eval_split == "auto" and not _has_both_classes(held) and _has_both_classes(train):
            held = None  # its failure balanced accuracy would be undefined: score a hold-out of train
    if held is None:
        train, held = _holdout(train, eval_fraction)
        source = f"stratified {held.num} of train (held out of training)"
    if max_eval is not None and held.num > max_eval:  # a seeded subset (splits may be ordered by policy)
        held = held.select(np.sort(np.random.default_rng(0).choice(held.num, max_eval, replace=False)))
    return train, held, source


def save_strip(path: Path, frames: dict, context: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = frames["true"].shape[0]
    cols = list(range(0, h, max(1, h // 10)))
    fig, axes = plt.subplots(3, len(cols), figsize=(1.3 * len(cols), 4.2), squeeze=False)
    for r, name in enumerate(("true", "recon", "imagined")):
        for c, t in enumerate(cols):
            ax = axes[r, c]
            ax.imshow(np.clip(frames[name][t], 0, 1))
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(f"+{t + 1}", fontsize=8)
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
    fig.suptitle(f"open loop from the posterior at step {context} (true actions)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="dataset directory with train/ [calibration/]")
    p.add_argument("--steps", type=int, default=None, help="override the preset's training steps")
    p.add_argument("--eval-fraction", type=float, default=0.1, help="train fraction held out when evaluating on train")
    p.add_argument("--eval-split", choices=("auto", "calibration", "train"), default="auto",
                   help="held-out set: calibration/, a stratified hold-out of train/, or auto (calibration if it "
                        "has failures, else a hold-out of train if train has them)")
    p.add_argument("--max-eval", type=int, default=-1, help="held-out trajectories to evaluate (-1: preset)")
    p.add_argument("--obs-keys", default=None, help="comma-separated observation keys (default: all)")
    p.add_argument("--discrete", type=int, default=None, help="categorical classes (0: Gaussian latent)")
    p.add_argument("--stoch", type=int, default=None)
    p.add_argument("--ensemble-heads", type=int, default=None, help="EnsembleRSSM baseline: K prior heads")
    p.add_argument("--compute-dtype", choices=("float32", "bfloat16"), default=None)
    p.add_argument("--horizon", type=int, default=20, help="open-loop imagination steps to evaluate")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    out = ensure_out_dir(args.out)
    max_eval = MAX_EVAL[args.preset] if args.max_eval < 0 else args.max_eval
    train, held, source = _split(args.data, args.eval_fraction, max_eval, args.eval_split)
    keys = args.obs_keys.split(",") if args.obs_keys else None
    overrides = {k: v for k, v in dict(discrete=args.discrete, stoch=args.stoch, ensemble_heads=args.ensemble_heads,
                                       compute_dtype=args.compute_dtype).items() if v is not None}
    config = world_model_preset(args.preset, obs_spec_from_trajectories(train, keys), train.action.shape[-1],
                                **overrides)
    tcfg = train_preset(args.preset, **({"steps": args.steps} if args.steps is not None else {}))
    if train.max_len < tcfg.seq_len:
        tcfg = train_preset(args.preset, steps=tcfg.steps, seq_len=train.max_len)
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    params, metrics = train_world_model(config, tcfg, key, train, None, out, progress=not args.no_progress)
    train_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    ev = evaluate_world_model(params, config, held, jax.random.fold_in(key, 1), horizon=args.horizon)
    eval_seconds = time.perf_counter() - t0
    frames, strip = None, None
    if config.image_keys:
        long = int(np.argmax(held.length))
        frames = open_loop_frames(params, config, held, long, jax.random.fold_in(key, 2), horizon=args.horizon)
        strip = out / "open_loop.png"
        save_strip(strip, frames, 5)
    w = failure_class_weights(config, train.label, train.valid_mask())
    result = {
        **{k: ev[k] for k in ("failure_accuracy", "failure_balanced_accuracy", "recon_mse", "imagination_mse")},
        "train_steps": metrics["train_steps"],
        "steps_per_second": metrics["steps_per_second"],
        "device": device_info(),
        "preset": args.preset, "data": str(args.data), "eval_split": source,
        "eval_trajectories": held.num, "train_trajectories": train.num,
        "failure_tpr": ev["failure_tpr"], "failure_tnr": ev["failure_tnr"], "failure_counts": ev["failure_counts"],
        "imagination_count": ev["imagination_count"], "imagination_context": ev["imagination_context"],
        "train_failure_fraction": float(np.mean(np.asarray(train.label)[train.valid_mask()] < 0)),
        "failure_class_weights": {"failure": float(w[0]), "safe": float(w[1])},
        "resumed_from": metrics["resumed_from"],
        "final_train_metrics": metrics["history"][-1] if metrics["history"] else None,
        "train_seconds": train_seconds, "eval_seconds": eval_seconds,
        "open_loop_png": str(strip) if strip else None,
        "world_model_dir": str(out),
    }
    write_json(out / "world_model.json", result)
    print(f"failure balanced accuracy {result['failure_balanced_accuracy']:.3f}  recon_mse {result['recon_mse']:.5f}  "
          f"imagination_mse[0,-1] {ev['imagination_mse'][0] if ev['imagination_mse'] else float('nan'):.5f} "
          f"{ev['imagination_mse'][-1] if ev['imagination_mse'] else float('nan'):.5f}  -> {out / 'world_model.json'}")
    return result


if __name__ == "__main__":
    main()
