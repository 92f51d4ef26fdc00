"""A saved filter around brax's training wrappers and around a gymnasium vector env.

    python examples/wrap_anywhere.py --filter examples/tiny_filter --out runs/wrap

1. brax: ``brax.envs.wrappers.training.wrap(BraxSafetyFilter(DubinsEnv(...), flt))`` (episode limit,
   auto-reset, vmap -- what brax's PPO / SAC trainers build) under brax's ``EvalWrapper``: the
   filter's rates arrive in ``state.metrics`` and so in brax's episode metrics.
2. gymnasium: ``GymVectorSafetyFilter(SyncVectorEnv([gym.make("unisafe_jax/Dubins-v0"), ...]), flt)``:
   one batched filter call per step for every sub-environment; a HALT is a truncation.

A random task policy drives both. Writes ``summary.json`` (per wrapper: steps, fallback / HALT
rates, mean cost).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))   # runnable from a checkout too

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset  # noqa: E402
from unisafe_jax.filter import load_filter  # noqa: E402
from unisafe_jax.io import write_json  # noqa: E402

PRESETS = {"smoke": dict(envs=4, steps=6), "quick": dict(envs=64, steps=60), "paper": dict(envs=256, steps=100)}


def brax_training(flt, envs: int, steps: int, seed: int = 0) -> dict:
    """brax's training wrappers around the filtered env; episode metrics as brax's evaluator sees them."""
    from brax.envs.wrappers.training import EvalWrapper, wrap

    from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig
    from unisafe_jax.wrappers import BraxSafetyFilter

    failure = flt.manifest["task"]["failure"] if flt.manifest and flt.manifest["task"] else "obstacle"
    env = DubinsEnv(DubinsEnvConfig(image_size=flt.obs_spec["image"][0][0], failure=failure))
    env = EvalWrapper(wrap(BraxSafetyFilter(env, flt), episode_length=20, action_repeat=1))
    key = jax.random.PRNGKey(seed)
    state = jax.jit(env.reset)(jax.random.split(key, envs))
    step = jax.jit(env.step)
    rates = {"filter_intervened": 0.0, "filter_halted": 0.0, "cost": 0.0}
    for t in range(steps):
        scores = jax.random.normal(jax.random.fold_in(key, t), (envs, env.action_size))
        state = step(state, scores)
        for k in rates:
            rates[k] += float(jnp.mean(state.metrics[k] if k in state.metrics else state.info[k])) / steps
    episodes = state.info["eval_metrics"].episode_metrics
    return {"steps": steps, "envs": envs, **{f"{k}_rate": v for k, v in rates.items()},
            "episode_metrics_keys": sorted(k for k in episodes if k.startswith("filter_"))}


def gym_vector(flt, envs: int, steps: int, seed: int = 0) -> dict:
    """A gymnasium SyncVectorEnv of the registered Dubins env under GymVectorSafetyFilter."""
    import gymnasium as gym

    import unisafe_jax.envs.dubins_gym  # noqa: F401  (registers unisafe_jax/Dubins-v0)
    from unisafe_jax.wrappers import GymVectorSafetyFilter

    size = flt.obs_spec["image"][0][0]
    failure = flt.manifest["task"]["failure"] if flt.manifest and flt.manifest["task"] else "obstacle"
    vec = gym.vector.SyncVectorEnv([lambda: gym.make("unisafe_jax/Dubins-v0", image_size=size, failure=failure)]
                                   * envs)
    venv = GymVectorSafetyFilter(vec, flt, obs_fn=lambda obs: {"image": obs})
    rng = np.random.default_rng(seed)
    venv.reset(seed=seed)
    fallback = halts = cost = 0.0
    truncations = 0
    for _ in range(steps):
        _, _, term, trunc, info = venv.step(rng.integers(0, 3, envs))
        fallback += info["filter_intervened"].mean() / steps
        halts += info["filter_halted"].mean() / steps
        cost += info["cost"].mean() / steps
        truncations += int(trunc.sum())
    venv.close()
    return {"steps": steps, "envs": envs, "filter_intervened_rate": float(fallback), "filter_halted_rate": float(halts),
            "cost_rate": float(cost), "truncations": truncations}


def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0], default_preset="smoke")
    p.add_argument("--filter", type=Path, required=True, help="a saved filter directory")
    args = p.parse_args(argv)
    pre = select_preset(PRESETS, args.preset)
    flt = load_filter(args.filter)
    out = ensure_out_dir(args.out, args)
    summary = {"brax_training_wrap": brax_training(flt, pre["envs"], pre["steps"], args.seed),
               "gymnasium_sync_vector_env": gym_vector(flt, pre["envs"], pre["steps"], args.seed)}
    write_json(out / "summary.json", summary)
    for name, s in summary.items():
        print(f"{name}: fallback {s['filter_intervened_rate']:.1%} of steps, HALT {s['filter_halted_rate']:.1%}, "
              f"cost {s['cost_rate']:.3f}")
    return summary


if __name__ == "__main__":
    main()
