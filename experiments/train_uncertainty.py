"""Train one uncertainty method on frozen world-model latents, calibrate its OOD threshold.

    python -m experiments.train_uncertainty --world-model WM_DIR --data DATA_DIR --method jrd_abs \
        --preset paper --out OUT

A shim over :func:`unisafe_jax.uncertainty.fit` (see it for the steps): ``DATA_DIR`` holds
``train/``, ``calibration/`` and optionally ``id_eval/`` (held-out ID trajectories) and ``ood_eval/``
(Dubins OOD-only); every split but train is encoded with posterior means (train too unless
``--sample-posterior``); epsilon_hat is calibrated on all calibration trajectories. Encoded latents
are cached in ``OUT/latents.npz`` (``--latents FILE`` reuses one). Writes ``OUT/params/``,
``OUT/uncertainty.json`` (epsilon_hat, score_scale, calibration and ID / OOD reports) and
``OUT/scores.npz``. Methods: jrd, jrd_abs, pairwise_cs, total (``--unit-variance``: the paper's
MSE-trained ensemble), max_aleatoric, density_z, density_za, ensemble_rssm.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax

from unisafe_jax.cli import base_parser, ensure_out_dir, with_devices
from unisafe_jax.uncertainty import METHODS, fit, uncertainty_preset
from unisafe_jax.uncertainty.encoded import encode_dataset, load_encoded, save_encoded


@with_devices
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--world-model", type=Path, default=None, help="world-model directory")
    p.add_argument("--data", type=Path, default=None, help="directory with train/, calibration/[, id_eval/, ood_eval/]")
    p.add_argument("--latents", type=Path, default=None, help="reuse encoded latents (latents.npz of a run)")
    p.add_argument("--method", choices=METHODS, required=True)
    p.add_argument("--num-members", type=int, default=None, help="K (default: 10 for Dubins, else 5)")
    p.add_argument("--steps", type=int, default=None, help="override training steps")
    p.add_argument("--unit-variance", action="store_true", help="MSE-trained means (TotalUncertainty's ensemble)")
    p.add_argument("--min-logvar", type=float, default=None, help="ensemble log-variance floor (default -40)")
    p.add_argument("--bootstrap", action="store_true", help="each member on its own bootstrap resample")
    p.add_argument("--compute-dtype", choices=("float32", "bfloat16"), default=None)
    p.add_argument("--alpha-trans", type=float, default=None)
    p.add_argument("--alpha-cal", type=float, default=None)
    p.add_argument("--id-eval-fraction", type=float, default=None,
                   help="without an id_eval/ split: calibration trajectories held out for the ID false-positive rate")
    p.add_argument("--band-y", type=float, default=None, help="Dubins OOD bands |y| > band_y")
    p.add_argument("--sample-posterior", action="store_true", help="train on posterior samples of the train split")
    p.add_argument("--imagined-horizon", type=int, default=None, help="also train on H-step imagination (opt-in)")
    p.add_argument("--imagined-starts", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        config = uncertainty_preset(
            args.preset, method=args.method, num_members=args.num_members, steps=args.steps,
            unit_variance=args.unit_variance or None, min_logvar=args.min_logvar, bootstrap=args.bootstrap or None,
            compute_dtype=args.compute_dtype, alpha_trans=args.alpha_trans, alpha_cal=args.alpha_cal,
            id_eval_fraction=args.id_eval_fraction, band_y=args.band_y, sample_posterior=args.sample_posterior or None,
            imagined_horizon=args.imagined_horizon, imagined_starts=args.imagined_starts)
    except ValueError as e:
        p.error(str(e))
    needs_wm = args.latents is None or config.imagined_horizon or config.method == "ensemble_rssm"
    if needs_wm and args.world_model is None:
        p.error("give --world-model (and --data, or --latents)" if args.latents is None else
                "--imagined-horizon and ensemble_rssm need --world-model")
    if args.latents is None and args.data is None:
        p.error("give --data (or --latents)")
    out = ensure_out_dir(args.out, args)
    key = jax.random.PRNGKey(args.seed)
    from unisafe_jax.world_model import WorldModel

    wm = WorldModel.load(args.world_model) if args.world_model is not None else None
    if args.latents is not None:
        splits = load_encoded(args.latents)
    else:
        splits = encode_dataset(wm, args.data, jax.random.fold_in(key, 0), config)
        save_encoded(out / "latents.npz", splits)
    u = fit(config, key, wm, splits["train"], splits["calibration"], id_eval=splits.get("id_eval"),
            ood_eval=splits.get("ood_eval"), workdir=out, progress=not args.no_progress)
    u = dataclasses.replace(u, report={**u.report, "world_model": str(args.world_model) if args.world_model else None,
                                       "data": str(args.data) if args.data else None, "preset": args.preset,
                                       "seed": args.seed})
    u.save(out)
    print({"method": u.method, "epsilon_hat": u.epsilon_hat, "score_scale": u.score_scale},
          u.report.get("ood_eval", u.report.get("id_eval")))
    return {**u.report, "method": u.method, "epsilon_hat": u.epsilon_hat, "score_scale": u.score_scale}


if __name__ == "__main__":
    main()
