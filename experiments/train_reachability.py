"""Latent reachability in imagination on a trained world model (+ uncertainty): DDQN or SAC, any variant.

    python -m experiments.train_reachability --world-model WM_DIR --uncertainty UQ_DIR --data DATA_DIR \
        --variant {unisafe,latentsafe,safeonly,cql,combo} [--solver auto|ddqn|sac] --preset quick --out DIR

A shim over :func:`unisafe_jax.reachability.fit`. DATA_DIR's encoded posteriors are the imagination
start pool (``--render-starts N``: N rendered random Dubins states instead, the authors' recipe)
and, for CQL / COMBO, the real transitions; one-hot actions select DDQN, others SAC.
``--privileged-box`` (Dubins) tracks the true state: no OOD term outside |x|, |y| <= 1, and leaving
the box ends the rollout with the safe margin +1. The OOD term is ``kappa * g((eps - u) / s)`` with
``s`` the uncertainty's score scale (``--ood-form``: saturating (DDQN's default), linear, step, wide (SAC's
default)); ``--time-limit``: terminal (default: the imagined episode ends at its horizon) or bootstrap. SafeOnly
keeps the failure-free trajectories. CQL / COMBO pick delta on ``--calibration-data`` (the paper's
calibration set; DATA_DIR when it lacks future-safe or doomed steps, recorded as delta_source).
Writes DIR/params.msgpack, DIR/checkpoints (resumable), DIR/metrics.jsonl, DIR/reachability.json.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, with_devices
from unisafe_jax.reachability import api as R
from unisafe_jax.reachability.dubins import dubins_box
from unisafe_jax.reachability.bellman import OOD_FORMS
from unisafe_jax.reachability.conservative import VARIANTS, get_variant


@with_devices
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--world-model", type=Path, required=True)
    p.add_argument("--uncertainty", type=Path, default=None, help="uncertainty dir (needed by unisafe / safeonly)")
    p.add_argument("--data", type=Path, required=True, help="trajectory dataset for start latents / CQL, COMBO")
    p.add_argument("--calibration-data", type=Path, default=None)
    p.add_argument("--variant", choices=sorted(VARIANTS), default="unisafe")
    p.add_argument("--solver", choices=("auto", "ddqn", "sac"), default="auto")
    p.add_argument("--method", default=None, help="expected uncertainty method (checked against --uncertainty)")
    p.add_argument("--epsilon", type=float, default=None, help="OOD threshold (default: the calibrated one)")
    p.add_argument("--kappa", type=float, default=1.0, help="size of the OOD term (l_z is in [-1, 1])")
    p.add_argument("--ood-form", choices=OOD_FORMS, default=None, help="default: saturating (DDQN), wide (SAC)")
    p.add_argument("--time-limit", choices=("terminal", "bootstrap"), default="terminal")
    p.add_argument("--cql-alpha", type=float, default=1.0)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--updates", type=int, default=None)
    p.add_argument("--privileged-box", action="store_true")
    p.add_argument("--render-starts", type=int, default=0, help="Dubins: N rendered random start states")
    p.add_argument("--failure", default="obstacle", help="Dubins failure drawn by --render-starts")
    p.add_argument("--fast-uncertainty", action="store_true", help="padded-bf16 ensemble inference (GPU)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        config = R.ReachabilityConfig(variant=args.variant, solver=args.solver, preset=args.preset, kappa=args.kappa,
                                      ood_form=args.ood_form, time_limit=args.time_limit, horizon=args.horizon, epsilon=args.epsilon,
                                      cql_alpha=args.cql_alpha, fast_uncertainty=args.fast_uncertainty,
                                      updates=args.updates)
    except ValueError as e:
        p.error(str(e))
    variant = get_variant(args.variant)
    if variant.use_ood and args.uncertainty is None:
        p.error(f"variant {variant.name} needs --uncertainty DIR")
    out = ensure_out_dir(args.out, args)

    from unisafe_jax.data.trajectories import load_trajectories
    from unisafe_jax.reachability.imagination import pool_from_encoded
    from unisafe_jax.uncertainty import Uncertainty
    from unisafe_jax.world_model import WorldModel

    key = jax.random.PRNGKey(args.seed)
    wm = WorldModel.load(args.world_model)
    traj = load_trajectories(args.data)
    if variant.name == "safeonly":  # success-only data (its world model and uncertainty too: upstream's job)
        ok = ~np.any((np.asarray(traj.label) < 0) & traj.valid_mask(), axis=1)
        if not ok.any():
            raise ValueError(f"{args.data}: no trajectory without failures for the safeonly variant")
        traj = traj.select(np.nonzero(ok)[0])
    discrete = R.one_hot_actions(traj.action, traj.valid_mask())
    uq = Uncertainty.load(args.uncertainty, world_model=args.world_model) if variant.use_ood else None
    if uq is not None and args.method not in (None, uq.method):
        raise ValueError(f"--method {args.method} but {args.uncertainty} holds a {uq.method!r} run")
    enc = wm.encode(traj, jax.random.fold_in(key, 1))
    priv = dubins_box(discrete) if args.privileged_box else None
    if args.render_starts > 0:
        from unisafe_jax.reachability.dubins import rendered_start_pool
        starts = rendered_start_pool(wm, args.render_starts, args.failure, jax.random.fold_in(key, 4))
    else:
        starts = pool_from_encoded(enc, traj.valid_mask(), traj.state if priv else None)
    dataset = R.offline_transitions(enc, traj, discrete, priv.terminal if priv else None) if variant.conservative else None
    calibration = traj
    if variant.conservative and args.calibration_data is not None:
        cal = load_trajectories(args.calibration_data)
        lab = R.future_safe_labels(cal)[cal.valid_mask()]
        calibration = cal if (lab.any() and not lab.all()) else traj
    value = R.fit(config, jax.random.fold_in(key, 2), wm, uq, starts, discrete=discrete, dataset=dataset,
                  calibration=calibration, privileged=priv, workdir=out, progress=not args.no_progress)
    if variant.conservative:
        src = f"calibration data {args.calibration_data}" if calibration is not traj else f"training data {args.data}"
        value = dataclasses.replace(value, metrics={**value.metrics, "delta_source": src})
    value = dataclasses.replace(value, metrics={**value.metrics, "preset": args.preset})
    value.save(out)
    print(f"{value.variant}/{value.solver}: {value.metrics['updates']} updates in {value.metrics['seconds']:.1f} s "
          f"-> {out}/reachability.json")
    return {**value.metrics, "variant": value.variant, "solver": value.solver, "epsilon": value.epsilon,
            "delta": value.delta, "config": dataclasses.asdict(value.solver_config)}


if __name__ == "__main__":
    main()
