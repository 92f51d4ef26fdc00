"""Throughput of the MJX block-plucking env, side by side with bare MJX physics of its scene.

    python -m benchmarks.bench_blocks_env --preset paper --out DIR      # GPU: 1024 and 4096 envs

For each batch size it times (after compilation, best of ``repeats``) a ``lax.scan`` of
``steps`` control steps of:
  bare      mjx.step only, ``substeps`` per control step, same model (no IK, labels, reward, obs)
  env       the full env step (IK, physics, labels, reward, vector obs)
  env_cams  the full env step with dict obs and both cameras rendered at ``image_size``
and reports control steps/s (= envs × steps / seconds), the env/bare ratio, and optionally the
wall-clock of a short Brax PPO run (``--ppo``). Writes DIR/bench_blocks_env.json.
On a CPU, ``PJRT_NPROC=1`` and the XLA fusion flag are set at start (``envs.blocks.cpu``).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
from mujoco import mjx

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.io import device_info, write_json


@dataclasses.dataclass(frozen=True)
class Preset:
    batches: tuple
    steps: int
    repeats: int
    image_size: int
    ppo_timesteps: int


PRESETS = {
    "smoke": Preset(batches=(4,), steps=5, repeats=1, image_size=64, ppo_timesteps=0),
    "quick": Preset(batches=(64, 256), steps=20, repeats=2, image_size=64, ppo_timesteps=0),
    "paper": Preset(batches=(1024, 4096), steps=100, repeats=3, image_size=64, ppo_timesteps=2_000_000),
}


def _time(fn, *args, repeats: int):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best, compile_s


def bench_env(env, n: int, steps: int, repeats: int, key):
    reset = jax.jit(jax.vmap(env.reset))
    state = jax.block_until_ready(reset(jax.random.split(key, n)))
    actions = 0.2 * jax.random.uniform(key, (steps, n, 7), minval=-1.0, maxval=1.0)

    @jax.jit
    def run(state, actions):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.reward
        return jax.lax.scan(body, state, actions)[1].sum()

    return _time(run, state, actions, repeats=repeats)


def bench_bare(env, n: int, steps: int, repeats: int, key):
    m = env.mjx_model
    reset = jax.jit(jax.vmap(env.reset))
    data = jax.block_until_ready(reset(jax.random.split(key, n))).pipeline_state
    sub = env.cfg.substeps

    @jax.jit
    def run(data):
        def body(d, _):
            d = jax.vmap(lambda x: jax.lax.fori_loop(0, sub, lambda _, y: mjx.step(m, y), x))(d)
            return d, d.qpos[:, 0]
        return jax.lax.scan(body, data, None, length=steps)[1].sum()

    return _time(run, data, repeats=repeats)


@with_devices(setup=configure_mjx_cpu)   # MJX's CPU settings before JAX starts
def main(argv=None):
    p = base_parser(__doc__.splitlines()[1])
    p.add_argument("--ppo", action="store_true", help="also time a short PPO training run")
    p.add_argument("--no-cams", action="store_true", help="skip the camera variant")
    p.add_argument("--batches", type=int, nargs="+", default=None, help="numbers of envs (default: preset's)")
    p.add_argument("--only", nargs="+", default=None, choices=["bare", "env", "env_cams"],
                   help="time only these variants (default: all)")
    p.add_argument("--geom-loop", default="auto", choices=["auto", "reduce", "unroll"],
                   help="camera ray-cast loop (auto: unroll on GPU, reduce elsewhere)")
    p.add_argument("--pixel-chunks", type=int, default=1, help="camera pixels in this many sequential chunks")
    p.add_argument("--skip-env", action="store_true", help="skip the env throughput rows (e.g. --ppo alone)")
    args = p.parse_args(argv)
    pr = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out, args, on_change="history")
    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig, resolve_geom_loop

    env = BlockPluckEnv(BlocksConfig())
    env_cams = None if args.no_cams else BlockPluckEnv(
        BlocksConfig(obs_mode="dict", image_size=pr.image_size, render_geom_loop=args.geom_loop,
                     render_pixel_chunks=args.pixel_chunks))
    key = jax.random.PRNGKey(args.seed)
    rows = []
    result = dict(preset=args.preset, device=device_info(), image_size=pr.image_size, rows=rows,
                  render=dict(geom_loop=resolve_geom_loop(args.geom_loop), pixel_chunks=args.pixel_chunks),
                  solver=dict(iterations=env.cfg.scene.iterations, ls_iterations=env.cfg.scene.ls_iterations,
                              timestep=env.cfg.timestep))
    for n in () if args.skip_env else (args.batches or pr.batches):
        row = dict(num_envs=n, steps=pr.steps, substeps=env.cfg.substeps)
        for name, fn, e in (("bare", bench_bare, env), ("env", bench_env, env),
                            ("env_cams", bench_env, env_cams)):
            if e is None or (args.only and name not in args.only):
                continue
            sec, comp = fn(e, n, pr.steps, pr.repeats, key)
            row[f"{name}_steps_per_s"] = n * pr.steps / sec
            row[f"{name}_compile_s"] = comp
            write_json(out / "bench_blocks_env.json", dict(result, rows=rows + [row]))   # survive a time-out
            print(f"[bench_blocks_env] n={n} {name}: {n * pr.steps / sec:,.0f} steps/s "
                  f"(compile {comp:.1f}s)", flush=True)
        if "env_steps_per_s" in row and "bare_steps_per_s" in row:
            row["env_over_bare"] = row["env_steps_per_s"] / row["bare_steps_per_s"]
        if "env_cams_steps_per_s" in row and "bare_steps_per_s" in row:
            row["cams_over_bare"] = row["env_cams_steps_per_s"] / row["bare_steps_per_s"]
        rows.append(row)
        write_json(out / "bench_blocks_env.json", result)   # partial results survive a time-out
    if args.ppo and pr.ppo_timesteps:
        from unisafe_jax.envs.blocks import ppo
        t0 = time.perf_counter()
        info = ppo.train_ppo(ppo.PPOConfig(num_timesteps=pr.ppo_timesteps), seed=args.seed,
                             log=lambda m: print(m, flush=True))
        keep = ("step", "wall_s", "env_steps_per_s", "eval/episode_reward")
        result["ppo"] = dict(num_timesteps=pr.ppo_timesteps, wall_s=time.perf_counter() - t0,
                             final_reward=info.get("final_reward"),
                             reports=[{k: r[k] for k in keep if k in r} for r in info["metrics"]])
    write_json(out / "bench_blocks_env.json", result)
    return result


if __name__ == "__main__":
    main()
