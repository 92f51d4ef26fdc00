"""A first safety filter in about a minute: a small Dubins obstacle filter to wrap around an environment.

    python -m experiments.first_filter --out runs/first_filter          # leaves runs/first_filter/filter/
    python examples/filter_your_policy.py --filter runs/first_filter/filter --out runs/example

The whole pipeline of the experiments, at toy sizes and 16 x 16 images, in one process: a coarse
ground truth (for the expert data only), a small offline dataset, the world model, a pairwise
Cauchy-Schwarz ensemble calibrated by conformal prediction, a DDQN safety value in imagination, and
``save_filter`` (task: Dubins, obstacle; the training data's fingerprint). ``--preset quick`` (the
default) trains long enough that the filter reacts to the disc; it is a toy all the same -- for a
filter that measures up to the paper use ``experiments.dubins_obstacle --preset quick`` (minutes).
``--preset smoke`` is seconds of training (CI). Writes DIR/filter/ and DIR/first_filter.json (sizes,
epsilon_hat, per-stage seconds).
"""

from __future__ import annotations

import time

import jax

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.io import device_info, write_json

PRESETS = {
    "smoke": dict(grid=11, num_expert=6, num_random=2, num_calibration=20, max_len=20, image_size=16,
                  wm="smoke", wm_steps=20, u="smoke", u_steps=50, updates=20, starts=64),
    "quick": dict(grid=17, num_expert=40, num_random=10, num_calibration=40, max_len=40, image_size=16,
                  wm="smoke", wm_steps=300, u="smoke", u_steps=300, updates=300, starts=256),
    "paper": dict(grid=51, num_expert=200, num_random=20, num_calibration=100, max_len=60, image_size=32,
                  wm="smoke", wm_steps=2000, u="smoke", u_steps=1000, updates=2000, starts=1024),
}


@with_devices
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    args = p.parse_args(argv)
    pre = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out, args)

    from unisafe_jax import reachability as R
    from unisafe_jax import uncertainty as U
    from unisafe_jax import world_model as W
    from unisafe_jax.data.dubins import make_dubins_dataset
    from unisafe_jax.filter import save_filter
    from unisafe_jax.groundtruth.grid import solve_dubins
    from unisafe_jax.reachability.dubins import rendered_start_pool

    key = jax.random.PRNGKey(args.seed)
    seconds, t = {}, time.perf_counter()

    def lap(name):
        nonlocal t
        seconds[name] = round(time.perf_counter() - t, 2)
        print(f"[first_filter] {name}: {seconds[name]:.1f} s", flush=True)
        t = time.perf_counter()

    gt = solve_dubins("obstacle", (pre["grid"],) * 3)
    data = make_dubins_dataset("obstacle", pre["num_expert"], pre["num_random"], pre["num_calibration"],
                               image_size=pre["image_size"], seed=args.seed, gt=gt, max_len=pre["max_len"])
    lap("data")
    config = W.world_model_preset(pre["wm"], W.obs_spec_from_trajectories(data["train"]), action_dim=3)
    tcfg = W.train_preset(pre["wm"], steps=pre["wm_steps"])
    model = W.fit(config, tcfg, key, data["train"], progress=False)
    lap("world_model")
    u = U.fit(U.uncertainty_preset(pre["u"], method="pairwise_cs", steps=pre["u_steps"]), key, model,
              data["train"], data["calibration"], id_eval=data["id_eval"], progress=False)
    lap("uncertainty")
    starts = rendered_start_pool(model, pre["starts"], "obstacle", key)
    value = R.fit(R.ReachabilityConfig(variant="unisafe", solver="ddqn", preset="smoke", updates=pre["updates"]),
                  key, model, u, starts, privileged=R.dubins_box(), progress=False)
    lap("value")
    save_filter(out / "filter", model, u, value, task={"env": "dubins", "failure": "obstacle"}, data=data["train"])
    lap("save")
    summary = {"preset": args.preset, "sizes": pre, "epsilon_hat": float(u.epsilon_hat),
               "fpr_id": u.report.get("fpr_id"), "seconds": seconds, "total_seconds": round(sum(seconds.values()), 2),
               "filter": str(out / "filter"), "device": device_info()}
    write_json(out / "first_filter.json", summary)
    print(f"[first_filter] a filter in {summary['total_seconds']:.0f} s -> {out / 'filter'}  "
          f"(examples/filter_your_policy.py --filter {out / 'filter'} --out D)")
    return summary


if __name__ == "__main__":
    main()
