"""Latent reachability in imagination on a trained world model (+ uncertainty): DDQN or SAC, any variant.

    python -m experiments.train_reachability --world-model WM_DIR --uncertainty UQ_DIR --data DATA_DIR \
        --variant {unisafe,latentsafe,safeonly,cql,combo} [--solver auto|ddqn|sac] --preset quick --out DIR

Inputs: WM_DIR from world-model training (``load_world_model``); UQ_DIR holds an ensemble
(``uncertainty.load_ensemble``: ensemble_params.npz + ensemble_config.json) and, unless
``--epsilon`` is given, ``calibration.json`` with the conformal threshold (key ``epsilon_hat``);
DATA_DIR a trajectory dataset (``data.trajectories``) whose encoded posteriors are the imagination
start pool and, for CQL, the training transitions. Actions that are one-hot in the data select
DDQN over that discrete set, otherwise SAC. ``--privileged-box`` (Dubins) switches the OOD term
off outside the box |x|, |y| <= 1 using the dataset's true states, advanced by the true dynamics.
SafeOnly keeps only the dataset's failure-free trajectories (give it a world model and ensemble
trained on success-only data too) and uses the margin kappa (eps - u) alone.
CQL / COMBO choose the filter threshold delta on ``--calibration-data`` (default: DATA_DIR):
a step is labelled safe when no failure label occurs from it to the end of its trajectory.

Writes DIR/params.msgpack (solver parameters), DIR/checkpoints (resumable), DIR/train_log.jsonl and
DIR/reachability.json (updates, updates_per_second, imagined_transitions_per_second, final losses,
epsilon, kappa, delta, device).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset
from unisafe_jax.io import atomic_write_bytes, device_info, read_json, write_json
from unisafe_jax.reachability import ddqn, sac
from unisafe_jax.reachability.conservative import get_variant, select_value_threshold
from unisafe_jax.reachability.env import Transition
from unisafe_jax.reachability.imagination import MarginSpec, latent_env, pool_from_encoded, uncertainty_apply

HORIZON = {"ddqn": 20, "sac": 30}


def one_hot_actions(action: np.ndarray, valid: np.ndarray) -> bool:
    a = np.asarray(action)[np.asarray(valid, bool)]
    return a.size > 0 and bool(np.all((a == 0) | (a == 1)) and np.all(a.sum(-1) == 1))


def dataset_transitions(enc: dict, traj, discrete: bool) -> Transition:
    """Encoded dataset transitions t -> t+1 (t < length - 1); the last transition is terminal."""
    n, t = traj.label.shape
    tt = np.arange(t - 1)[None]
    m = tt < (np.asarray(traj.length)[:, None] - 1)
    act = np.asarray(traj.action)[:, :-1][m]
    return Transition(obs=jnp.asarray(enc["feat"][:, :-1][m]),
                      action=jnp.asarray(act.argmax(-1).astype(np.int32) if discrete else act),
                      margin=jnp.asarray(enc["margin"][:, 1:][m]), next_obs=jnp.asarray(enc["feat"][:, 1:][m]),
                      terminal=jnp.asarray((tt + 1 == np.asarray(traj.length)[:, None] - 1)[m]),
                      done=jnp.asarray((tt + 1 == np.asarray(traj.length)[:, None] - 1)[m]))


def future_safe_labels(traj) -> np.ndarray:
    """(N, T) bool: no failure label from step t to the end of the trajectory."""
    lab = np.asarray(traj.label)
    fail = (lab < 0) & traj.valid_mask()
    return ~np.flip(np.cumsum(np.flip(fail, 1), 1) > 0, 1)


def rendered_dubins_pool(wm_params, wm_config, n: int, failure: str, key):
    """N random in-box Dubins states s1 = f(s0, a), rendered as (s0, s1) and encoded; priv = s1."""
    from unisafe_jax.envs import dubins
    from unisafe_jax.reachability.imagination import pool_from_sequences

    if len(wm_config.image_keys) != 1 or wm_config.vector_keys:
        raise ValueError("--render-starts needs a world model that reads exactly one image (Dubins)")
    cfg = dubins.DubinsConfig()
    k1, k2, k3, k4 = jax.random.split(key, 4)
    s0 = jnp.concatenate([jax.random.uniform(k1, (n, 2), minval=-cfg.box, maxval=cfg.box),
                          jax.random.uniform(k2, (n, 1), maxval=dubins.TWO_PI)], -1)
    a = jax.random.randint(k3, (n,), 0, len(dubins.DISCRETE_ACTIONS))
    s1 = dubins.step_discrete(s0, a, cfg)
    imgs = dubins.render(jnp.stack([s0, s1], 1), size=wm_config.image_size, failure=failure, config=cfg)
    act = jnp.stack([jax.nn.one_hot(a, wm_config.action_dim), jnp.zeros((n, wm_config.action_dim))], 1)
    return pool_from_sequences(wm_params, wm_config, {wm_config.image_keys[0]: imgs}, act, k4, priv=s1,
                               sample=False)


def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--world-model", type=Path, required=True)
    p.add_argument("--uncertainty", type=Path, default=None, help="ensemble dir (needed by unisafe / safeonly)")
    p.add_argument("--data", type=Path, required=True, help="trajectory dataset for start latents / CQL")
    p.add_argument("--calibration-data", type=Path, default=None)
    p.add_argument("--variant", choices=("unisafe", "latentsafe", "safeonly", "cql", "combo"), default="unisafe")
    p.add_argument("--solver", choices=("auto", "ddqn", "sac"), default="auto")
    p.add_argument("--method", default=None, help="uncertainty method (default: the one of --uncertainty)")
    p.add_argument("--epsilon", type=float, default=None, help="OOD threshold (default: UQ_DIR/calibration.json)")
    p.add_argument("--kappa", type=float, default=1.0)
    p.add_argument("--cql-alpha", type=float, default=1.0)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--updates", type=int, default=None)
    p.add_argument("--privileged-box", action="store_true")
    p.add_argument("--render-starts", type=int, default=0,
                   help="Dubins: start pool = N random states in the box rendered with one step of history "
                        "and encoded (the authors' recipe) instead of the dataset posteriors")
    p.add_argument("--failure", default="obstacle", help="Dubins failure drawn by --render-starts")
    p.add_argument("--fast-uncertainty", action="store_true",
                   help="ensemble in its padded-bf16 inference form (faster imagination on GPUs; "
                        "epsilon_hat stays the float32 calibration's)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    out = ensure_out_dir(args.out)
    variant = get_variant(args.variant)

    from unisafe_jax.data.trajectories import load_trajectories
    from unisafe_jax.world_model import encode_trajectories, load_world_model

    key = jax.random.PRNGKey(args.seed)
    wm_config, wm_params = load_world_model(args.world_model)
    traj = load_trajectories(args.data)
    if variant.name == "safeonly":
        # success-only data: drop every trajectory with a failure label (WM_DIR and UQ_DIR must
        # likewise come from success-only training; that is upstream's job)
        ok = ~np.any((np.asarray(traj.label) < 0) & traj.valid_mask(), axis=1)
        if not ok.any():
            raise ValueError(f"{args.data}: no trajectory without failures for the safeonly variant")
        traj = traj.select(np.nonzero(ok)[0])
    valid = traj.valid_mask()
    discrete = one_hot_actions(traj.action, valid)
    solver = ("ddqn" if discrete else "sac") if args.solver == "auto" else args.solver
    if solver == "ddqn" and not discrete:
        raise ValueError("--solver ddqn needs one-hot (discrete) actions in the dataset")
    enc = encode_trajectories(wm_params, wm_config, traj, 64, jax.random.fold_in(key, 1), sample=False)

    priv_kw = {}
    priv = None
    if args.privileged_box:
        from unisafe_jax.envs import dubins
        priv = traj.state
        acts = dubins.DISCRETE_ACTIONS
        priv_kw = dict(priv_step=(lambda s, a: dubins.step_discrete(s, a)) if solver == "ddqn"
                       else (lambda s, a: dubins.step(s, a[..., 0] * dubins.DubinsConfig().u_max)),
                       priv_mask=lambda s: dubins.in_box(s))
    if args.render_starts > 0:
        pool = rendered_dubins_pool(wm_params, wm_config, args.render_starts, args.failure,
                                    jax.random.fold_in(key, 4))
        if not args.privileged_box:
            pool = pool.replace(priv=None)
    else:
        pool = pool_from_encoded(enc, valid, priv)

    if variant.use_ood:
        if args.uncertainty is None:
            raise ValueError(f"variant {variant.name} needs --uncertainty DIR")
        from unisafe_jax.uncertainty import load_uncertainty_params
        run = load_uncertainty_params(args.uncertainty, world_model_dir=args.world_model,
                                      fast=args.fast_uncertainty)
        if args.method not in (None, run["method"]):
            raise ValueError(f"--method {args.method} but {args.uncertainty} holds a {run['method']!r} run")
        args.method = run["method"]
        u_params = run["params"]
        u_fn = uncertainty_apply(run["method"], run["config"])
        if args.epsilon is None and run["epsilon_hat"] is None:
            raise ValueError(f"{args.uncertainty}: the calibration found no finite threshold; pass --epsilon")
        epsilon = float(run["epsilon_hat"]) if args.epsilon is None else args.epsilon
    else:
        u_params, u_fn, epsilon = {}, (lambda p, z, a: jnp.zeros(z.shape[:1], z.dtype)), 0.0
    if not np.isfinite(epsilon):
        raise ValueError(f"epsilon must be finite, got {epsilon} (no finite conformal threshold?)")

    horizon = args.horizon or HORIZON[solver]
    env = latent_env(wm_params, wm_config, u_fn, u_params, pool, epsilon, args.kappa,
                     MarginSpec(use_lz=variant.use_lz, use_ood=variant.use_ood), horizon,
                     discrete_actions=jnp.eye(wm_config.action_dim) if solver == "ddqn" else None, **priv_kw)
    dataset = dataset_transitions(enc, traj, solver == "ddqn") if not variant.imagination else None

    presets = ddqn.PRESETS if solver == "ddqn" else sac.PRESETS
    config = select_preset(presets, args.preset)
    changes = {"num_updates": args.updates} if args.updates else {}
    if variant.conservative:
        changes["cql_alpha"] = args.cql_alpha
    config = dataclasses.replace(config, **changes)
    train = ddqn.ddqn_train if solver == "ddqn" else sac.sac_train
    state, history, seconds = train(config, env, jax.random.fold_in(key, 2), ckpt_dir=out / "checkpoints",
                                    log_path=out / "train_log.jsonl", progress=not args.no_progress, dataset=dataset)
    from flax import serialization
    params = state.params if solver == "ddqn" else {"actor": state.actor_params, "critic": state.critic_params}
    atomic_write_bytes(out / "params.msgpack", serialization.to_bytes(params))

    def values(feat):
        f = jnp.asarray(feat)
        if solver == "ddqn":
            return ddqn.value(config, env.num_actions, state.params, f)
        return sac.value(config, env, state.actor_params, state.critic_params, f)

    delta, delta_bacc = None, None
    if variant.conservative:
        cal = traj if args.calibration_data is None else load_trajectories(args.calibration_data)
        cenc = enc if args.calibration_data is None else encode_trajectories(
            wm_params, wm_config, cal, 64, jax.random.fold_in(key, 3), sample=False)
        cm = cal.valid_mask()
        v = np.asarray(jax.jit(values)(jnp.asarray(cenc["feat"][cm])))
        delta, delta_bacc = select_value_threshold(v, future_safe_labels(cal)[cm])

    updates = int(state.updates)
    resumed_from = int(history[0]["resumed_from"]) if history else updates
    run_updates = updates - resumed_from          # updates done by THIS invocation (after a resume)
    per_update_transitions = config.num_envs / getattr(config, "updates_per_step", 1)
    result = {
        "variant": variant.name, "variant_note": variant.note, "solver": solver, "preset": args.preset,
        "fast_uncertainty": bool(args.fast_uncertainty),
        "updates": updates, "seconds": seconds, "resumed_from": resumed_from,
        "updates_per_second": run_updates / max(seconds, 1e-9) if run_updates else None,
        "imagined_transitions_per_second": 0.0 if dataset is not None else
        (run_updates * per_update_transitions / max(seconds, 1e-9) if run_updates else None),
        "final_losses": history[-1] if history else {}, "epsilon": epsilon, "kappa": args.kappa,
        "uncertainty_method": args.method if variant.use_ood else None, "delta": delta,
        "delta_balanced_accuracy": delta_bacc, "horizon": horizon, "start_pool": int(pool.deter.shape[0]),
        "privileged_box": args.privileged_box, "config": dataclasses.asdict(config), "device": device_info(),
        "note": "seconds = wall time of this invocation's training chunks incl. compilation; rates count "
                "only this invocation's updates (a resumed run continues from resumed_from)",
    }
    write_json(out / "reachability.json", result)
    print(f"{variant.name}/{solver}: {updates} updates in {seconds:.1f} s -> {out}/reachability.json")
    return result


if __name__ == "__main__":
    main()
