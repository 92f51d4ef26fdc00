"""Solver check without any world model: DDQN / SAC on the TRUE Dubins state vs the grid ground truth.

    python -m experiments.dubins_privileged_reachability --solver {ddqn,sac} --preset {smoke,quick,paper} --out DIR

The "imagination" is the privileged Dubins dynamics (``reachability.privileged.dubins_env``,
features (x, y, cos theta, sin theta), disc failure, leaving the grid square = safe, as in the
ground truth). After training, the learned state value ``V(s) = min(l(s), max_a Q(s, a))`` (DDQN) or
``min(l(s), Q(s, pi_safe(s)))`` (SAC) is compared by sign with the converged grid value
(``groundtruth.grid.solve_dubins``) on a 51 x 51 x 8 grid (x, y over the ground-truth extent,
theta = 2 pi k / 8); positive = safe. Writes DIR/results.json (balanced_accuracy, tpr, tnr, updates,
seconds, ...; ``raw_*`` = the same metrics for max_a Q alone) and DIR/value_slices.png.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.envs import dubins
from unisafe_jax.io import device_info, write_json
from unisafe_jax.metrics import binary_classification
from unisafe_jax.reachability import ddqn, privileged, sac

EVAL_GRID = (51, 51, 8)
GT_THETA = 48          # ground-truth theta resolution (a multiple of 8: the eval slices are nodes)

# The SAC quick preset is shrunk so that it fits a CPU in minutes (see sac.PRESETS).
DDQN_PRESETS = {k: v for k, v in ddqn.PRESETS.items()}
SAC_PRESETS = {k: v for k, v in sac.PRESETS.items()}
HORIZON = {"ddqn": 20, "sac": 30}


def eval_states(gt, n_theta: int = EVAL_GRID[2]) -> np.ndarray:
    """(nx, ny, n_theta, 3) states on the ground-truth x, y nodes and theta = 2 pi k / n_theta."""
    th = 2 * np.pi * np.arange(n_theta) / n_theta
    X, Y, T = np.meshgrid(np.asarray(gt.x), np.asarray(gt.y), th, indexing="ij")
    return np.stack([X, Y, T], -1).astype(np.float32)


def learned_values(solver: str, config, env, state, states: jnp.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(raw max_a Q, state value min(l, max_a Q)) at states (..., 3)."""
    shape = states.shape[:-1]
    feats = privileged.features(states.reshape(-1, 3))
    if solver == "ddqn":
        raw = ddqn.value(state.params, config, env.num_actions, feats)
    else:
        raw = sac.value(state.actor_params, state.critic_params, config, env, feats)
    l = dubins.margin_fn("obstacle")(states.reshape(-1, 3))
    return np.asarray(raw).reshape(shape), np.asarray(jnp.minimum(l, raw)).reshape(shape)


def plot_slices(path, gt_values, learned, states, thetas=(0, 2, 4, 6)) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(thetas), figsize=(4 * len(thetas), 4))
    x, y = states[:, 0, 0, 0], states[0, :, 0, 1]
    vmax = float(np.max(np.abs(learned)))
    for ax, k in zip(axes, thetas):
        im = ax.imshow(learned[:, :, k].T, origin="lower", extent=(x[0], x[-1], y[0], y[-1]), cmap="RdBu",
                       vmin=-vmax, vmax=vmax)
        ax.contour(x, y, learned[:, :, k].T, levels=[0.0], colors="k", linewidths=1.5)
        ax.contour(x, y, gt_values[:, :, k].T, levels=[0.0], colors="lime", linewidths=1.5, linestyles="--")
        ax.set_title(f"theta = {np.degrees(states[0, 0, k, 2]):.0f} deg")
        ax.set_aspect("equal")
    fig.colorbar(im, ax=axes, shrink=0.8, label="learned V (black: V=0, green dashed: ground truth)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


@with_devices
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--solver", choices=("ddqn", "sac"), default="ddqn")
    p.add_argument("--updates", type=int, default=None, help="override the preset's number of updates")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    out = ensure_out_dir(args.out, args)
    from unisafe_jax.groundtruth.grid import solve_dubins

    t0 = time.perf_counter()
    gt = solve_dubins("obstacle", grid=(EVAL_GRID[0], EVAL_GRID[1], GT_THETA))
    gt_seconds = time.perf_counter() - t0
    states = eval_states(gt)
    gt_values = np.asarray(gt.values)[:, :, :: GT_THETA // EVAL_GRID[2]]

    discrete = args.solver == "ddqn"
    env = privileged.dubins_env("obstacle", discrete=discrete, horizon=HORIZON[args.solver])
    presets = DDQN_PRESETS if discrete else SAC_PRESETS
    config = select_preset(presets, args.preset)
    if args.updates is not None:
        config = dataclasses.replace(config, num_updates=args.updates)
    key = jax.random.PRNGKey(args.seed)
    train = ddqn.ddqn_train if discrete else sac.sac_train
    state, history, seconds = train(config, env, key, workdir=out,
                                    progress=not args.no_progress)
    raw, v = learned_values(args.solver, config, env, state, jnp.asarray(states))
    true_safe = gt_values > 0
    m = binary_classification(v > 0, true_safe)
    m_raw = binary_classification(raw > 0, true_safe)
    updates = int(state.updates)
    resumed_from = int(history[0]["resumed_from"]) if history else updates
    run_updates = updates - resumed_from          # updates done by THIS invocation (after a resume)
    results = {
        "solver": args.solver, "preset": args.preset, "seed": args.seed,
        "balanced_accuracy": m["balanced_accuracy"], "tpr": m["tpr"], "tnr": m["tnr"], "fpr": m["fpr"],
        "accuracy": m["accuracy"], "f1": m["f1"], "precision": m["precision"],
        "raw_balanced_accuracy": m_raw["balanced_accuracy"], "raw_tpr": m_raw["tpr"], "raw_tnr": m_raw["tnr"],
        "updates": updates, "seconds": seconds, "resumed_from": resumed_from,
        "updates_per_second": run_updates / max(seconds, 1e-9) if run_updates else None,
        "imagined_transitions": updates * config.num_envs // getattr(config, "updates_per_step", 1),
        "gt_seconds": gt_seconds, "gt_safe_fraction": float(true_safe.mean()), "gt_info": gt.info,
        "eval_grid": list(EVAL_GRID), "final_metrics": history[-1] if history else {},
        "config": dataclasses.asdict(config), "device": device_info(),
        "note": "seconds = wall time of the training chunks incl. compilation (this run only; a resumed "
                "run counts only the remaining chunks)",
    }
    write_json(out / "results.json", results)
    np.savez(out / "values.npz", learned=v, raw=raw, gt=gt_values, states=states)
    plot_slices(out / "value_slices.png", gt_values, v, states)
    print(f"{args.solver}/{args.preset}: B.Acc {m['balanced_accuracy']:.4f} (TPR {m['tpr']:.3f}, TNR {m['tnr']:.3f}) "
          f"raw B.Acc {m_raw['balanced_accuracy']:.4f}, {updates} updates in {seconds:.1f} s -> {out}/results.json")
    return results


if __name__ == "__main__":
    main()
