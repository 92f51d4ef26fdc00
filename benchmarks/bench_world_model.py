"""World-model throughput: training steps/s and the latency of a 20-step imagination of 4096 latents.

    python -m benchmarks.bench_world_model --preset {smoke,quick,paper} --out DIR [--dtypes float32,bfloat16]

``paper`` = the Dubins configuration of the paper (128x128 RGB, deter 512, Gaussian stoch 32, CNN
depth 32, batch 16 x 32, 3 one-hot actions). Data are random images of the right shape (speed
does not depend on content). Training: steps/s of jitted ``lax.scan`` chunks of K steps (after a
compiling warm-up chunk), once as one ``lax.scan`` per chunk and once as a host loop over a
jitted step (the CPU default), for the ratio. Imagination:
open-loop (given actions) and closed-loop (a linear argmax policy on feat), 20 steps, 4096 start
latents, median wall time of repeated calls. Writes DIR/bench_world_model.json.
"""

from __future__ import annotations

import dataclasses
import functools
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._xla import xla_flops
from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.io import device_info, write_json
from unisafe_jax.world_model import (feat_dim, get_feat, imagine, initial_state, init_train_state, make_train_chunk,
                                     train_preset, world_model_preset)
from unisafe_jax.world_model import sampler
from unisafe_jax.world_model.model import failure_class_weights
from unisafe_jax.world_model.train import train_step

PRESETS = {
    "smoke": dict(arch="smoke", image=32, batch=4, length=8, chunk=5, chunks=3, latents=256, n=8, t=16, repeats=3),
    "quick": dict(arch="quick", image=64, batch=16, length=16, chunk=10, chunks=3, latents=1024, n=16, t=40,
                  repeats=3),
    "paper": dict(arch="paper", image=128, batch=16, length=32, chunk=50, chunks=4, latents=4096, n=32, t=100,
                  repeats=10),
}
ACTIONS = 3
HORIZON = 20


def random_dataset(n: int, t: int, size: int, seed: int = 0) -> Trajectories:
    rng = np.random.default_rng(seed)
    length = np.full(n, t, np.int32)
    a = np.eye(ACTIONS, dtype=np.float32)[rng.integers(0, ACTIONS, (n, t))]
    label = np.where(rng.random((n, t)) < 0.05, -1, 1).astype(np.int8)
    return Trajectories(obs={"image": rng.integers(0, 256, (n, t, size, size, 3), dtype=np.uint8)}, action=a,
                        label=label, state=np.zeros((n, t, 1), np.float32),
                        is_first=np.arange(t)[None].repeat(n, 0) == 0, is_last=np.arange(t)[None].repeat(n, 0) == t - 1,
                        length=length)


def _block(tree):
    return jax.block_until_ready(tree)


def _time_chunks(fn, state, data, starts, weights, chunks: int):
    """(compile + first chunk seconds, per-chunk seconds, last metrics) of ``chunks`` timed chunks."""
    t0 = time.perf_counter()
    state, m = _block(fn(state, data, starts, weights))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, m = _block(fn(state, data, starts, weights))
        times.append(time.perf_counter() - t0)
    return compile_s, times, m


# Dense bf16 tensor-core peaks (FLOP/s) from the vendors' data sheets, by a substring of the device name.
BF16_PEAK = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def bf16_peak(kind: str) -> float:
    return next((v for k, v in BF16_PEAK.items() if k in kind), float("nan"))


def bench_training(config, tcfg, data, starts, weights, chunk: int, chunks: int) -> dict:
    state = init_train_state(config, tcfg, jax.random.PRNGKey(0))
    fn = make_train_chunk(config, tcfg, chunk)
    compile_s, times, m = _time_chunks(fn, state, data, starts, weights, chunks)
    # FLOPs of one jitted training step, outside any chunk scan (XLA counts a while-loop body once;
    # the RSSM's observe scan inside the step is counted once too: the convolutions dominate).
    flops = xla_flops(jax.jit(functools.partial(train_step, config, tcfg)), state, data, starts, weights)
    sps = chunk * len(times) / sum(times)
    peak = bf16_peak(jax.devices()[0].device_kind)
    return {"chunk": chunk, "compile_and_first_chunk_s": compile_s, "chunk_seconds": times,
            "steps_per_second": sps, "final_loss": float(m["loss"]), "xla_flops_per_step": flops,
            "achieved_flops_per_second": flops * sps, "bf16_peak_flops_per_second": peak,
            "fraction_of_bf16_peak": flops * sps / peak}


def bench_training_seeds(config, tcfg, traj, seeds: int, chunk: int, chunks: int) -> dict:
    """S world models in one vmapped step (``make_train_chunk(..., seeds=True)``): model-steps/s."""
    from unisafe_jax.world_model.train import init_train_states, stack_datasets

    data, starts, weights = stack_datasets(config, [traj] * seeds)
    state = init_train_states(config, tcfg, jax.random.split(jax.random.PRNGKey(0), seeds))
    fn = make_train_chunk(config, tcfg, chunk, seeds=True)
    compile_s, times, m = _time_chunks(fn, state, data, starts, weights, chunks)
    sps = chunk * len(times) / sum(times)
    return {"seeds": seeds, "chunk": chunk, "compile_and_first_chunk_s": compile_s, "chunk_seconds": times,
            "steps_per_second": sps, "model_steps_per_second": seeds * sps, "final_loss": float(jnp.mean(m["loss"]))}


def bench_imagination(config, params, latents: int, repeats: int) -> dict:
    key = jax.random.PRNGKey(1)
    s0 = initial_state(config, (latents,))
    start = dataclasses.replace(s0, deter=jax.random.normal(key, s0.deter.shape) * 0.5,
                                stoch=jax.random.normal(key, s0.stoch.shape))
    actions = jax.nn.one_hot(jax.random.randint(key, (latents, HORIZON), 0, ACTIONS), ACTIONS)
    w = jax.random.normal(key, (feat_dim(config), ACTIONS))
    policy = lambda feat, k: jax.nn.one_hot(jnp.argmax(feat @ w, -1), ACTIONS)
    open_loop = jax.jit(lambda p, s, a, k: get_feat(imagine(p, config, s, k, actions=a)[0]))
    closed_loop = jax.jit(lambda p, s, k: get_feat(imagine(p, config, s, k, policy=policy, horizon=HORIZON)[0]))
    out = {}
    for name, call in (("open_loop", lambda: open_loop(params, start, actions, key)),
                       ("policy", lambda: closed_loop(params, start, key))):
        t0 = time.perf_counter()
        _block(call())
        first = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            _block(call())
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        out[name] = {"compile_and_first_s": first, "median_s": med, "min_s": min(times),
                     "latent_steps_per_second": latents * HORIZON / med}
    return out


@with_devices
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0], default_preset="smoke")
    p.add_argument("--dtypes", default=None, help="comma-separated compute dtypes (default: float32 on CPU, "
                                                   "float32,bfloat16 on GPU)")
    p.add_argument("--seeds", default="", help="comma-separated seed counts S to also train vmapped (e.g. 3,8)")
    p.add_argument("--no-compare", action="store_true",
                   help="time only the default chunk mode (lax.scan on GPU, host loop on CPU)")
    args = p.parse_args(argv)
    pre = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out, args, on_change="history")
    dtypes = args.dtypes.split(",") if args.dtypes else (
        ["float32"] if jax.default_backend() == "cpu" else ["float32", "bfloat16"])
    traj = random_dataset(pre["n"], pre["t"], pre["image"], args.seed)
    results = {"preset": args.preset, "device": device_info(), "image_size": pre["image"],
               "batch": [pre["batch"], pre["length"]], "imagination": {"latents": pre["latents"], "horizon": HORIZON},
               "runs": {}}
    for dt in dtypes:
        config = world_model_preset(pre["arch"], (("image", (pre["image"],) * 2 + (3,), "uint8"),), ACTIONS,
                                    compute_dtype=dt)
        tcfg = train_preset("paper", batch_size=pre["batch"], seq_len=pre["length"])
        data = sampler.device_dataset(config, traj)
        starts = sampler.valid_starts(traj.length)
        weights = jnp.asarray(failure_class_weights(config, traj.label))
        run = {"config": {"deter": config.deter, "stoch": config.stoch, "discrete": config.discrete,
                          "cnn_depth": config.cnn_depth, "hidden": config.hidden, "compute_dtype": dt}}
        for mode in ("scan", "loop") if not args.no_compare else ("auto",):
            run[f"train_{mode}"] = bench_training(config, dataclasses.replace(tcfg, scan_chunk=mode), data, starts,
                                                  weights, pre["chunk"], pre["chunks"])
        if not args.no_compare:
            run["scan_over_loop_speedup"] = run["train_scan"]["steps_per_second"] / run["train_loop"]["steps_per_second"]
        for sd in [int(x) for x in args.seeds.split(",") if x]:
            r = bench_training_seeds(config, tcfg, traj, sd, pre["chunk"], pre["chunks"])
            run[f"train_seeds{sd}"] = r
            print(f"[{dt}] {sd} vmapped seeds: {r['steps_per_second']:.2f} steps/s = "
                  f"{r['model_steps_per_second']:.1f} model-steps/s", flush=True)
            write_json(out / "bench_world_model.json", {**results, "runs": {**results["runs"], dt: run}})
        auto = "scan" if jax.default_backend() != "cpu" else "loop"
        run["train"] = run.get(f"train_{auto}", run.get("train_auto"))
        params = init_train_state(config, tcfg, jax.random.PRNGKey(0))["params"]
        run["imagine"] = bench_imagination(config, params, pre["latents"], pre["repeats"])
        results["runs"][dt] = run
        write_json(out / "bench_world_model.json", results)   # partial results survive a time-out
        print(f"[{dt}] train {run['train']['steps_per_second']:.2f} steps/s "
              f"({run['train']['xla_flops_per_step'] / 1e9:.1f} GFLOP/step, "
              f"{100 * run['train']['fraction_of_bf16_peak']:.2f}% of bf16 peak); imagine {HORIZON} x {pre['latents']}: "
              f"{1e3 * run['imagine']['open_loop']['median_s']:.1f} ms (open loop), "
              f"{1e3 * run['imagine']['policy']['median_s']:.1f} ms (policy)", flush=True)
    write_json(out / "bench_world_model.json", results)
    return results


if __name__ == "__main__":
    main()
