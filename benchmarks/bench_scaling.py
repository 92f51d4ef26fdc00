"""Data-parallel scaling over devices (``unisafe_jax.sharding``): throughput at 1, 2, 4, ... devices.

    python -m benchmarks.bench_scaling --preset paper --out DIR [--device-counts 1,2,4,8] [--skip-mjx]

For each device count n (default: 1, 2, 4, ... up to every visible device), inside
``data_parallel(n)``, after a compiling warm-up:

  world_model_strong  world-model training steps/s at the preset's global batch (split n ways)
  world_model_weak    the same with a global batch of n x the preset's (samples/s grows if it scales)
  seeds_per_device    n world models vmapped, one per device (``sharding.per_device``): model-steps/s
  ensemble            ensemble training steps/s at a global batch of n x the preset's
  blocks_env_cams     MJX block env steps/s with both cameras, n x the preset's envs (``--skip-mjx``
                      leaves it out; needs mujoco-mjx)

and each row's efficiency against n x the 1-device row (1.0 = linear; the strong row's ideal is n x
too). Data are random (speed does not depend on content). On a CPU, test it with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (host "devices" share the cores: the
numbers check the plumbing, not scaling). Writes DIR/bench_scaling.json after every row.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

from benchmarks.bench_world_model import ACTIONS, random_dataset
from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset
from unisafe_jax.io import device_info, write_json
from unisafe_jax.sharding import data_parallel, replicate, shard_batch
from unisafe_jax.uncertainty.ensemble import EnsembleConfig, init_ensemble, make_chunk_fn
from unisafe_jax.world_model import init_train_state, make_train_chunk, sampler, train_preset, world_model_preset
from unisafe_jax.world_model.model import failure_class_weights
from unisafe_jax.world_model.train import init_train_states, stack_datasets


@dataclasses.dataclass(frozen=True)
class Preset:
    arch: str
    image: int
    batch: int              # world-model windows per step (the 1-device / strong-scaling batch)
    length: int
    n: int                  # random trajectories
    t: int
    chunk: int
    chunks: int
    ens_members: int
    ens_d_in: int
    ens_d_out: int
    ens_batch: int
    envs: int               # MJX environments per device
    env_steps: int


PRESETS = {
    "smoke": Preset("smoke", 16, 8, 6, 8, 12, 2, 2, 4, 16, 8, 64, 4, 3),
    "quick": Preset("quick", 64, 16, 16, 16, 40, 5, 3, 5, 135, 128, 256, 64, 10),
    "paper": Preset("paper", 128, 16, 32, 32, 100, 20, 3, 5, 544, 512, 512, 1024, 50),
}


def _timed(fn, state, *args, chunks: int):
    """(compile + first call s, best of ``chunks`` calls s); ``fn(state, *args) -> (state, metrics)``."""
    t0 = time.perf_counter()
    state, m = jax.block_until_ready(fn(state, *args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, m = jax.block_until_ready(fn(state, *args))
        best = min(best, time.perf_counter() - t0)
    return first, best


def world_model_row(pr: Preset, batch: int, seed: int) -> dict:
    traj = random_dataset(pr.n, pr.t, pr.image, seed)
    config = world_model_preset(pr.arch, (("image", (pr.image,) * 2 + (3,), "uint8"),), ACTIONS)
    tcfg = train_preset("paper", batch_size=batch, seq_len=pr.length)
    data = sampler.device_dataset(config, traj)
    args = replicate((init_train_state(config, tcfg, jax.random.PRNGKey(seed)), data,
                      sampler.valid_starts(traj.length), jnp.asarray(failure_class_weights(config, traj.label))))
    first, best = _timed(make_train_chunk(config, tcfg, pr.chunk), *args, chunks=pr.chunks)
    return {"batch": batch, "compile_s": first, "steps_per_s": pr.chunk / best,
            "samples_per_s": pr.chunk * batch / best}


def seeds_row(pr: Preset, seeds: int, seed: int) -> dict:
    config = world_model_preset(pr.arch, (("image", (pr.image,) * 2 + (3,), "uint8"),), ACTIONS)
    tcfg = train_preset("paper", batch_size=pr.batch, seq_len=pr.length)
    trajs = [random_dataset(pr.n, pr.t, pr.image, seed + i) for i in range(seeds)]
    data, starts, weights = stack_datasets(config, trajs)
    state = init_train_states(config, tcfg, jax.random.split(jax.random.PRNGKey(seed), seeds))
    args = shard_batch((state, data, starts, weights))
    first, best = _timed(make_train_chunk(config, tcfg, pr.chunk, seeds=True, shard_windows=False), *args,
                         chunks=pr.chunks)
    return {"seeds": seeds, "compile_s": first, "model_steps_per_s": seeds * pr.chunk / best}


def ensemble_row(pr: Preset, batch: int, seed: int) -> dict:
    from unisafe_jax.uncertainty.ensemble import EnsembleTrainState, _optimizer

    cfg = EnsembleConfig(num_members=pr.ens_members, d_in=pr.ens_d_in, d_out=pr.ens_d_out, batch_size=batch)
    key = jax.random.PRNGKey(seed)
    x = jax.random.normal(key, (8192, pr.ens_d_in))
    y = jax.random.normal(key, (8192, pr.ens_d_out))
    params = init_ensemble(cfg, key)
    state = replicate(EnsembleTrainState(step=jnp.zeros((), jnp.int32), params=params,
                                         opt_state=_optimizer(cfg).init(params.members), key=key))
    chunk = make_chunk_fn(cfg, *replicate((x, y)), None)
    steps = 10 * pr.chunk
    first, best = _timed(lambda s: chunk(s, steps), state, chunks=pr.chunks)
    return {"batch": batch, "compile_s": first, "steps_per_s": steps / best, "samples_per_s": steps * batch / best}


def blocks_row(pr: Preset, envs: int, seed: int) -> dict:
    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig

    env = BlockPluckEnv(BlocksConfig(obs_mode="dict", image_size=64))
    key = jax.random.PRNGKey(seed)
    state = shard_batch(jax.jit(jax.vmap(env.reset))(jax.random.split(key, envs)))
    actions = shard_batch(0.2 * jax.random.uniform(key, (pr.env_steps, envs, 7), minval=-1.0, maxval=1.0), axis=1)

    @jax.jit
    def run(state, actions):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.reward
        s, r = jax.lax.scan(body, state, actions)
        return s, r.sum()

    first, best = _timed(run, state, actions, chunks=pr.chunks)
    return {"envs": envs, "compile_s": first, "env_steps_per_s": envs * pr.env_steps / best}


def _efficiency(rows: list[dict], key: str) -> None:
    base = next((r for r in rows if r["devices"] == 1), None)
    for r in rows:
        r["efficiency"] = r[key] / (r["devices"] * base[key]) if base else float("nan")


def main(argv=None):
    p = base_parser(__doc__.splitlines()[0], default_preset="smoke")
    p.add_argument("--device-counts", default=None, help="comma-separated device counts (default: 1, 2, 4, ...)")
    p.add_argument("--skip-mjx", action="store_true", help="leave out the MJX block env row")
    p.add_argument("--only", nargs="+", default=None,
                   choices=["world_model_strong", "world_model_weak", "seeds_per_device", "ensemble",
                            "blocks_env_cams"])
    args = p.parse_args(argv)
    if not args.skip_mjx and (args.only is None or "blocks_env_cams" in args.only):
        from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
        configure_mjx_cpu()           # before the first JAX call below starts the backend
    pr = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out, args, on_change="history")
    total = jax.device_count()
    counts = ([int(c) for c in args.device_counts.split(",")] if args.device_counts else
              [2 ** i for i in range(total.bit_length()) if 2 ** i <= total])
    bad = [c for c in counts if c < 1 or c > total]
    if bad:
        p.error(f"--device-counts {bad}: this process sees {total} device(s)")
    benches = {
        "world_model_strong": (lambda n: world_model_row(pr, pr.batch, args.seed), "steps_per_s"),
        "world_model_weak": (lambda n: world_model_row(pr, pr.batch * n, args.seed), "samples_per_s"),
        "seeds_per_device": (lambda n: seeds_row(pr, n, args.seed), "model_steps_per_s"),
        "ensemble": (lambda n: ensemble_row(pr, pr.ens_batch * n, args.seed), "samples_per_s"),
        "blocks_env_cams": (lambda n: blocks_row(pr, pr.envs * n, args.seed), "env_steps_per_s"),
    }
    if args.skip_mjx:
        benches.pop("blocks_env_cams")
    result = {"preset": args.preset, "device": device_info(), "visible_devices": total, "device_counts": counts,
              "rows": {}}
    for name, (fn, key) in benches.items():
        if args.only and name not in args.only:
            continue
        rows = result["rows"][name] = []
        for n in counts:
            with data_parallel(n):
                row = {"devices": n, **fn(n)}
            rows.append(row)
            _efficiency(rows, key)
            write_json(out / "bench_scaling.json", result)
            print(f"[bench_scaling] {name} devices={n}: {key}={row[key]:,.1f} "
                  f"(efficiency {row['efficiency']:.2f}, compile {row['compile_s']:.1f}s)", flush=True)
    write_json(out / "bench_scaling.json", result)
    return result


if __name__ == "__main__":
    main()
