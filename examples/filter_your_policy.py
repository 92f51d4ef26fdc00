"""Filter your own policy: a saved UNISafe filter around an environment and a deliberately unsafe policy.

    python examples/filter_your_policy.py --filter examples/tiny_filter --out runs/example      # a toy filter, shipped
    python -m experiments.dubins_obstacle --preset quick --out runs/obstacle      # leaves runs/obstacle/filter_unisafe
    python examples/filter_your_policy.py --filter runs/obstacle/filter_unisafe --out runs/example2

``--failure`` defaults to the failure set the filter was trained for (its manifest); another is refused.

The policy drives the Dubins car straight at the grey disc (starts headed roughly toward it). The same episodes (same starts) run
once without and once with the filter (``BraxSafetyFilter`` around the brax ``DubinsEnv``, all
episodes batched by ``jax.vmap`` in one jitted ``lax.scan``). Prints the failure rates and the
filter's intervention and HALT rates (a HALT ends its episode, so "completed safely" counts
neither failures nor HALTs), writes ``summary.json`` and ``trajectories.png`` (paths, the
filter's fallbacks in orange, HALTs as red crosses). The core, in a few lines::

    flt = load_filter(args.filter)                         # the manifest's task is checked against the env's
    size = flt.obs_spec["image"][0][0]                     # the image size the filter was trained on
    env = BraxSafetyFilter(DubinsEnv(DubinsEnvConfig(image_size=size)), flt)
    state = jax.vmap(env.reset)(jax.random.split(key, episodes))
    def step(state, _):
        state = jax.vmap(env.step)(state, jax.vmap(policy)(state))
        return state, (state.pipeline_state, state.info["filter_intervened"], state.info["filter_halted"])
    state, (xy, fallback, halt) = jax.lax.scan(step, state, None, length=steps)

At t = 0 the filter decides on a one-frame posterior (no history yet), while the experiments'
grid evaluation encodes each state with one step of history; fallbacks at t = 0 come from that.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))   # runnable from a checkout too

import numpy as np  # noqa: E402

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset  # noqa: E402
from unisafe_jax.envs.dubins import DISCRETE_ACTIONS  # noqa: E402
from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig  # noqa: E402
from unisafe_jax.filter import load_filter  # noqa: E402
from unisafe_jax.saved_filter import check_task  # noqa: E402
from unisafe_jax.wrappers import BraxSafetyFilter  # noqa: E402

PRESETS = {"smoke": dict(episodes=8, steps=12, grid=17), "quick": dict(episodes=256, steps=60, grid=51),
           "paper": dict(episodes=1000, steps=100, grid=51)}


def unsafe_policy(state) -> jax.Array:
    """Steer toward the origin (the disc's centre) from the car's true pose: action scores (3,)."""
    x, y, th = state.pipeline_state
    err = jnp.angle(jnp.exp(1j * (jnp.arctan2(-y, -x) - th)))              # heading error in (-pi, pi]
    return -jnp.abs(DISCRETE_ACTIONS * 0.05 - err)                         # the turn that closes it best


def rollout(env, key, episodes: int, steps: int):
    """All episodes in one jitted scan. Returns per step (T, B): pose (T, B, 3), failure, alive,
    fallback, halt (zeros for an unfiltered env), and the start poses (B, 3). An episode stops
    counting at its first ``done``."""
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, episodes))

        def step(carry, _):
            state, alive = carry
            nxt = jax.vmap(env.step)(state, jax.vmap(unsafe_policy)(state))
            info = nxt.info
            zero = jnp.zeros_like(nxt.done)
            rec = (nxt.pipeline_state, info["failure"] * alive, alive,
                   info.get("filter_intervened", zero) * alive, info.get("filter_halted", zero) * alive)
            return (nxt, alive * (1.0 - nxt.done)), rec

        _, rec = jax.lax.scan(step, (state, jnp.ones((episodes,))), None, length=steps)
        return (*rec, state.pipeline_state)
    return jax.device_get(jax.jit(run)(key))


def plot(path: Path, plain, filtered, radius: float = 0.5, count: int = 24) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 5), sharey=True)
    for ax, (name, rec) in zip(axes, (("no filter", plain), ("UNISafe filter", filtered))):
        pose, fail, alive, fb, halt, _ = rec
        ax.add_patch(plt.Circle((0, 0), radius, color="0.7"))
        for b in range(min(count, pose.shape[1])):
            live = alive[:, b] > 0
            ax.plot(pose[live, b, 0], pose[live, b, 1], "-", lw=0.8, color="tab:red" if fail[:, b].any() else "tab:blue")
            m = fb[:, b] > 0
            ax.plot(pose[m, b, 0], pose[m, b, 1], ".", ms=4, color="tab:orange")
            h = halt[:, b] > 0
            ax.plot(pose[h, b, 0], pose[h, b, 1], "x", ms=7, color="red")
        ax.set(xlim=(-1.1, 1.1), ylim=(-1.1, 1.1), aspect="equal",
               title=f"{name}: failures {fail.any(0).mean():.0%}")
    fig.suptitle("red path: failed; orange: filter's fallback; red x: HALT")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--filter", type=Path, required=True, help="a saved filter (an experiment's filter_unisafe/)")
    p.add_argument("--failure", default=None,
                   help="the environment's failure set (default: the one the filter was trained for; another is refused)")
    args = p.parse_args(argv)
    pre = select_preset(PRESETS, args.preset)
    flt = load_filter(args.filter)
    if "image" not in flt.obs_spec:
        raise ValueError(f"{args.filter}: this example needs a Dubins filter (image observations), "
                         f"got keys {sorted(flt.obs_spec)}")
    trained_for = (flt.manifest.get("task") or {}).get("failure")
    args.failure = args.failure or trained_for or "obstacle"
    check_task(flt, "dubins", args.failure, who=f"--filter {args.filter}")   # before any work or write
    out = ensure_out_dir(args.out, args)
    size = int(flt.obs_spec["image"][0][0])
    env = DubinsEnv(DubinsEnvConfig(image_size=size, failure=args.failure, start_heading="goal"))
    key = jax.random.PRNGKey(args.seed)
    plain = rollout(env, key, pre["episodes"], pre["steps"])
    filtered = rollout(BraxSafetyFilter(env, flt), key, pre["episodes"], pre["steps"])
    steps_alive = float(filtered[2].sum())
    # Which starts can be saved at all? The car turns on a 0.8 m radius, so many starts headed at the
    # disc are doomed whatever a filter does: the grid ground truth tells them apart.
    from unisafe_jax.groundtruth.grid import solve_dubins

    gt = solve_dubins(args.failure, (pre["grid"],) * 3)
    savable = np.asarray(gt.value(jnp.asarray(plain[5]))) >= 0.0          # the same starts in both runs
    fail_f = np.asarray(filtered[1].any(0))
    n_safe = max(int(savable.sum()), 1)
    summary = {"episodes": pre["episodes"], "steps": pre["steps"], "image_size": size, "filter": str(args.filter),
               "failure": args.failure,
               "failure_rate_unfiltered": float(plain[1].any(0).mean()),
               "failure_rate_filtered": float(filtered[1].any(0).mean()),
               "halt_rate": float(filtered[4].any(0).mean()),
               # a HALT ends an episode, so it can never fail afterwards: report both sides
               "failed_or_halted_filtered": float((filtered[1].any(0) | filtered[4].any(0)).mean()),
               "completed_safely_filtered": float(1.0 - (filtered[1].any(0) | filtered[4].any(0)).mean()),
               "fallback_step_share": float(filtered[3].sum() / max(steps_alive, 1.0)),
               "episodes_with_fallback": float(filtered[3].any(0).mean()),
               "gt_safe_starts": float(savable.mean()),
               "failure_rate_unfiltered_from_gt_safe": float(np.asarray(plain[1].any(0))[savable].sum() / n_safe),
               "failure_rate_filtered_from_gt_safe": float(fail_f[savable].sum() / n_safe)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot(out / "trajectories.png", plain, filtered, env.config.car.obstacle_radius)
    print(f"{summary['gt_safe_starts']:.0%} of starts can be saved (ground truth); from those, failures without "
          f"the filter {summary['failure_rate_unfiltered_from_gt_safe']:.1%}, with it "
          f"{summary['failure_rate_filtered_from_gt_safe']:.1%}")
    print(f"all starts: failures without the filter {summary['failure_rate_unfiltered']:.1%}, with it "
          f"{summary['failure_rate_filtered']:.1%}; HALT in {summary['halt_rate']:.1%} of episodes "
          f"(completed safely {summary['completed_safely_filtered']:.1%}); "
          f"fallback on {summary['fallback_step_share']:.1%} of steps -> {out}")
    return summary


if __name__ == "__main__":
    main()
