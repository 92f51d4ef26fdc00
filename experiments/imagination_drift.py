"""How often imagined in-distribution transitions score above eps_hat, per imagination step.

    python -m experiments.imagination_drift --world-model WM_DIR --data DATA_DIR \
        --uncertainty U_DIR [U_DIR ...] --preset {smoke,quick,paper} --out DIR

Takes calibration trajectories long enough for ``context + horizon`` steps, encodes the first
``context`` steps (posterior means), then imagines ``horizon`` steps open loop with the
trajectories' own actions (prior means). For each uncertainty run (``experiments.train_uncertainty``
output) it reports the share of posterior transitions above its eps_hat and the same share for
imagined transitions at every imagination step. The actions stay in distribution, so a share that
grows with the step is the world model's drift being scored as OOD. Writes ``DIR/drift.json``.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.io import device_info, write_json

PRESETS = {"smoke": dict(trajectories=4, context=2, horizon=4),
           "quick": dict(trajectories=40, context=5, horizon=24),
           "paper": dict(trajectories=200, context=5, horizon=30)}


@with_devices
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--world-model", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True, help="dataset directory with calibration/")
    p.add_argument("--uncertainty", type=Path, nargs="+", required=True, help="train_uncertainty output dirs")
    args = p.parse_args(argv)
    pre = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out, args)
    from unisafe_jax.data.trajectories import load_trajectories
    from unisafe_jax.uncertainty import load_uncertainty
    from unisafe_jax.world_model import get_feat, imagine, load_world_model, observe

    params, cfg = load_world_model(args.world_model)
    traj = load_trajectories(args.data / "calibration")
    c, h = pre["context"], pre["horizon"]
    n_steps = c + h
    sel = np.nonzero(np.asarray(traj.length) >= n_steps)[0][:pre["trajectories"]]
    if len(sel) == 0:
        raise ValueError(f"{args.data / 'calibration'}: no trajectory has {n_steps} steps")
    obs = {k: np.asarray(v)[sel, :n_steps] for k, v in traj.obs.items()}
    act = np.asarray(traj.action, np.float32)[sel, :n_steps]
    first = np.asarray(traj.is_first)[sel, :n_steps]
    post, _ = observe(params, cfg, obs, act, first, jax.random.PRNGKey(args.seed), sample=False)
    start = jax.tree_util.tree_map(lambda x: x[:, c - 1], post)
    img, _ = imagine(params, cfg, start, jax.random.PRNGKey(args.seed + 1), actions=act[:, c - 1:n_steps - 1],
                     sample=False)                                    # img[:, k] ~ post[:, c + k]
    f_post = np.asarray(get_feat(post))[:, c:n_steps - 1]             # (B, h - 1, F), transitions t = c .. c+h-2
    f_img = np.asarray(get_feat(img))[:, :-1]                          # the same steps, imagined
    a = act[:, c:n_steps - 1]                                          # a_t taken after state t
    flat = lambda x: x.reshape(-1, x.shape[-1])
    rows = {}
    for d in args.uncertainty:
        run = load_uncertainty(d, args.world_model)
        eps = run["epsilon_hat"]
        u_post = np.asarray(run["fn"](flat(f_post), flat(a))).reshape(len(sel), -1)
        u_img = np.asarray(run["fn"](flat(f_img), flat(a))).reshape(len(sel), -1)
        rows[str(d)] = {"method": run["method"], "epsilon_hat": eps,
                        "posterior_above_eps": float(np.mean(u_post > eps)),
                        "imagined_above_eps_by_step": np.mean(u_img > eps, axis=0).tolist()}
        print(f"{run['method']:14s} eps {eps:.3f}  posterior {rows[str(d)]['posterior_above_eps']:.3f}  "
              f"imagined by step {np.round(rows[str(d)]['imagined_above_eps_by_step'], 2).tolist()}", flush=True)
    result = {"preset": args.preset, "trajectories": int(len(sel)), "context": c, "horizon": h,
              "world_model": str(args.world_model), "runs": rows, "device": device_info()}
    write_json(out / "drift.json", result)
    return result


if __name__ == "__main__":
    main()
