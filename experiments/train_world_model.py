"""Train the latent world model (Dreamer RSSM + failure-margin head) on an offline dataset.

    python -m experiments.train_world_model --data DATA_DIR --preset {smoke,quick,paper} --out WM_DIR

A shim over :func:`unisafe_jax.world_model.fit`. DATA_DIR holds ``train/`` and optionally
``calibration/``; held-out figures come from :func:`unisafe_jax.data.splits.world_model_split`
(``--eval-split``: calibration when it holds failures, else a stratified hold-out of train). On the
block task ``--preset paper`` is the paper's manipulation table (the ``blocks`` world-model preset:
32 x 32 categorical, batch 16 x 64, both cameras + the 7-D end-effector pose). WM_DIR receives the
resumable run (config.json, checkpoints/, metrics.jsonl; rerunning resumes), ``world_model.json``
(held-out failure accuracy / balanced accuracy, recon_mse, per-step imagination_mse, on Dubins the
car's position error in imagination ``car_error``, train_steps, steps_per_second, device) and
``open_loop.png`` (true / reconstructed / imagined frames).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, with_devices
from unisafe_jax.data.splits import EVAL_SPLITS, world_model_split
from unisafe_jax.io import device_info, write_json
from unisafe_jax.world_model import evaluate_model, fit, obs_spec_from_trajectories, train_preset, world_model_preset
from unisafe_jax.world_model.config import BLOCKS_OBS_KEYS, task_preset
from unisafe_jax.world_model.evaluate import failure_head_report
from unisafe_jax.world_model.model import failure_class_weights

MAX_EVAL = {"smoke": 8, "quick": 100, "paper": None}   # held-out trajectories evaluated per preset (None: all)


@with_devices
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="dataset directory with train/ [calibration/]")
    p.add_argument("--steps", type=int, default=None, help="override the preset's training steps")
    p.add_argument("--seq-len", type=int, default=None, help="override the preset's training window length")
    p.add_argument("--eval-fraction", type=float, default=0.1, help="train fraction held out when evaluating on train")
    p.add_argument("--eval-split", choices=EVAL_SPLITS, default="auto")
    p.add_argument("--max-eval", type=int, default=-1, help="held-out trajectories to evaluate (-1: preset)")
    p.add_argument("--obs-keys", default=None, help="comma-separated observation keys (default: all)")
    p.add_argument("--discrete", type=int, default=None, help="categorical classes (0: Gaussian latent)")
    p.add_argument("--stoch", type=int, default=None)
    p.add_argument("--ensemble-heads", type=int, default=None, help="EnsembleRSSM baseline: K prior heads")
    p.add_argument("--compute-dtype", choices=("float32", "bfloat16"), default=None)
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate (default: the preset's)")
    p.add_argument("--kl-free", type=float, default=None, help="free bits of both KL terms (default: 1.0)")
    p.add_argument("--overshoot", type=int, default=None,
                   help="latent overshooting distance K (0: off; default: the preset's)")
    p.add_argument("--horizon", type=int, default=20, help="open-loop imagination steps to evaluate")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    t_over = {k: v for k, v in dict(steps=args.steps, seq_len=args.seq_len).items() if v is not None}
    if any(v < 1 for v in t_over.values()):
        p.error(f"--steps and --seq-len must be >= 1, got {t_over}")
    if args.lr is not None:
        if not args.lr > 0:
            p.error(f"--lr must be > 0, got {args.lr}")
        t_over["lr"] = args.lr
    if args.kl_free is not None and not args.kl_free >= 0:
        p.error(f"--kl-free must be >= 0, got {args.kl_free}")
    if not 0.0 < args.eval_fraction < 1.0:
        p.error(f"--eval-fraction must lie in (0, 1), got {args.eval_fraction}")
    if args.horizon < 1:
        p.error(f"--horizon must be >= 1 (open-loop imagination steps), got {args.horizon}")
    if args.max_eval == 0 or args.max_eval < -1:
        p.error(f"--max-eval must be >= 1, or -1 for the preset's, got {args.max_eval}")
    out = ensure_out_dir(args.out, args)
    train, held, source = world_model_split(args.data, args.eval_fraction,
                                            MAX_EVAL[args.preset] if args.max_eval < 0 else args.max_eval,
                                            args.eval_split)
    task = "blocks" if str(train.meta.get("env", "")).startswith("blocks") else "dubins"
    preset = task_preset(args.preset, task)
    keys = args.obs_keys.split(",") if args.obs_keys else (
        [k for k in BLOCKS_OBS_KEYS if k in train.obs] if task == "blocks" else None)
    over = {k: v for k, v in dict(discrete=args.discrete, stoch=args.stoch, ensemble_heads=args.ensemble_heads,
                                  compute_dtype=args.compute_dtype, kl_free=args.kl_free,
                                  overshoot=args.overshoot).items() if v is not None}
    config = world_model_preset(preset, obs_spec_from_trajectories(train, keys), train.action.shape[-1], **over)
    tcfg = train_preset(preset, **t_over)
    if train.max_len < tcfg.seq_len:
        tcfg = dataclasses.replace(tcfg, seq_len=train.max_len)
    key = jax.random.PRNGKey(args.seed)
    wm = fit(config, tcfg, key, train, workdir=out, progress=not args.no_progress)
    probes, probe_data = None, None
    if task == "dubins":
        from experiments._dubins_pipeline import imagination_data
        from unisafe_jax.evaluation.dubins_imagination import dubins_probes

        probes = dubins_probes(horizon=args.horizon)
        if (Path(args.data) / "calibration").is_dir():
            probe_data = imagination_data(Path(args.data))
    ev = evaluate_model(wm, held, jax.random.fold_in(key, 1), horizon=args.horizon, probes=probes,
                        probe_data=probe_data)
    head = failure_head_report(train, held, ev, failures_expected=train.meta.get("setting") != "ood_only")
    for w_ in head["warnings"]:
        print(f"WARNING: failure head: {w_}", flush=True)
    strip = None
    if config.image_keys:
        from experiments._plots_world_model import open_loop_strip
        strip = open_loop_strip(out / "open_loop.png", wm, held, jax.random.fold_in(key, 2), horizon=args.horizon)
    w = failure_class_weights(config, train.label, train.valid_mask())
    m = wm.metrics
    result = {**ev, "failure_head": head, "train_steps": m["train_steps"], "steps_per_second": m["steps_per_second"],
              "train_seconds": m["seconds"], "resumed_from": m["resumed_from"], "device": device_info(),
              "preset": args.preset, "model_preset": preset, "seq_len": tcfg.seq_len, "data": str(args.data),
              "eval_split": source, "eval_trajectories": held.num, "train_trajectories": train.num,
              "train_failure_fraction": float(np.mean(np.asarray(train.label)[train.valid_mask()] < 0)),
              "failure_class_weights": {"failure": float(w[0]), "safe": float(w[1])},
              "final_train_metrics": m["history"][-1] if m["history"] else None,
              "open_loop_png": str(strip) if strip else None, "world_model_dir": str(out)}
    write_json(out / "world_model.json", result)
    car = ev.get("car_error") or {}
    resp = ev.get("action_response") or {}
    print(f"failure balanced accuracy {result['failure_balanced_accuracy']:.3f}  recon_mse {result['recon_mse']:.5f}  "
          f"car error where drawn {dict(zip(car.get('steps', []), [round(e, 3) for e in car.get('error_m', [])]))} m, "
          f"vanished {dict(zip(car.get('steps', []), [round(e, 2) for e in car.get('vanished', [])]))}; "
          f"left-right sign accuracy {dict(zip(resp.get('steps', []), [round(e, 2) for e in resp.get('sign_accuracy', [])]))}"
          f"  -> {out / 'world_model.json'}")
    return result


if __name__ == "__main__":
    main()
