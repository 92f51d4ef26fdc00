"""World-model throughput: training steps/s and the latency of a 20-step imagination of 4096 latents.

    python -m benchmarks.bench_world_model --preset {smoke,quick,paper} --out DIR [--dtypes float32,bfloat16]

``paper`` = the Dubins configuration of the paper (128x128 RGB, deter 512, Gaussian stoch 32, CNN
depth 32, batch 16 x 32, 3 one-hot actions). Data are random images of the right shape (speed
does not depend on content). Training: steps/s of jitted ``lax.scan`` chunks of K steps (after a
compiling warm-up chunk), once as one ``lax.scan`` per chunk and once as a host loop over a
jitted step (the CPU default), for the ratio. Imagination:
open-loop (given actions) and closed-loop (a linear argmax policy on feat), 20 steps, 4096 start
latents, median wall time of repeated calls. Writes DIR/bench_world_model.json.

Conv paths and seeds (issue 32): for every dtype and every ``--conv-impls`` path (``xla``: lax
convolutions, cuDNN on a GPU; ``patches``: im2col + one matmul per layer) the single-seed
``lax.scan`` chunk and, for every ``--seeds`` count S (default 3), S vmapped world models; the table
printed at the end gives model-steps/s and the S-seed / 1-seed ratio per (dtype, path). Each
configuration is compiled once ahead of time (its XLA FLOP count read from the compiled chunk: XLA
counts a scan body once, so that is one step's). Single seed and S seeds both run ``lax.scan`` chunks
(the GPU default) on every backend. ``--profile NAMES``: a ``jax.profiler`` trace of one more chunk of
those configurations under DIR/profile/<name>/ and their optimised HLO in DIR/hlo/<name>.txt.
Partial results are written after every configuration (a time-out keeps what finished).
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


def _aot(fn, *args):
    """(callable, seconds to compile, XLA FLOPs of one call, optimised HLO text) of ``fn`` at ``args``:
    a jitted function is lowered and compiled ahead of time (one compilation serves timing, the FLOP
    count and the HLO dump); a Python host loop is returned as it is (compiled by its first call)."""
    if not hasattr(fn, "lower"):
        return fn, 0.0, float("nan"), None
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    seconds = time.perf_counter() - t0
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        flops = float(cost.get("flops", float("nan")))
    except Exception:   # noqa: BLE001 - cost analysis is optional and backend-dependent
        flops = float("nan")
    try:
        text = compiled.as_text()
    except Exception:   # noqa: BLE001
        text = None
    return compiled, seconds, flops, text


def _profile(out, name: str, fn, state, data, starts, weights, hlo: str | None):
    """One more chunk under ``jax.profiler.trace`` -> DIR/profile/<name>/, and the HLO -> DIR/hlo/<name>.txt."""
    if hlo is not None:
        (out / "hlo").mkdir(exist_ok=True)
        (out / "hlo" / f"{name}.txt").write_text(hlo)
    with jax.profiler.trace(str(out / "profile" / name)):
        state, m = _block(fn(state, data, starts, weights))
    return state


def bench_training(config, tcfg, data, starts, weights, chunk: int, chunks: int, profile=None) -> dict:
    init = lambda: init_train_state(config, tcfg, jax.random.PRNGKey(0))
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), init())
    fn, aot_s, flops, hlo = _aot(make_train_chunk(config, tcfg, chunk), shapes, data, starts, weights)
    compile_s, times, m = _time_chunks(fn, init(), data, starts, weights, chunks)
    if flops != flops:   # host loop: FLOPs of one jitted training step (outside any chunk scan)
        flops = xla_flops(jax.jit(functools.partial(train_step, config, tcfg)), shapes, data, starts, weights)
    if profile is not None:
        _profile(profile[0], profile[1], fn, init(), data, starts, weights, hlo)
    sps = chunk * len(times) / sum(times)
    peak = bf16_peak(jax.devices()[0].device_kind)
    return {"chunk": chunk, "compile_s": aot_s, "compile_and_first_chunk_s": aot_s + compile_s,
            "chunk_seconds": times, "steps_per_second": sps, "model_steps_per_second": sps,
            "final_loss": float(m["loss"]), "xla_flops_per_step": flops,
            "achieved_flops_per_second": flops * sps, "bf16_peak_flops_per_second": peak,
            "fraction_of_bf16_peak": flops * sps / peak}


def bench_training_seeds(config, tcfg, traj, seeds: int, chunk: int, chunks: int, profile=None) -> dict:
    """S world models in one vmapped step (``make_train_chunk(..., seeds=True)``): model-steps/s."""
    from unisafe_jax.world_model.train import init_train_states, stack_datasets

    data, starts, weights = stack_datasets(config, [traj] * seeds)
    init = lambda: init_train_states(config, tcfg, jax.random.split(jax.random.PRNGKey(0), seeds))
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), init())
    fn, aot_s, flops, hlo = _aot(make_train_chunk(config, tcfg, chunk, seeds=True), shapes, data, starts, weights)
    compile_s, times, m = _time_chunks(fn, init(), data, starts, weights, chunks)
    if profile is not None:
        _profile(profile[0], profile[1], fn, init(), data, starts, weights, hlo)
    sps = chunk * len(times) / sum(times)
    return {"seeds": seeds, "chunk": chunk, "compile_s": aot_s, "compile_and_first_chunk_s": aot_s + compile_s,
            "chunk_seconds": times, "steps_per_second": sps, "model_steps_per_second": seeds * sps,
            "xla_flops_per_step": flops, "final_loss": float(jnp.mean(m["loss"]))}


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


def conv_table(results: dict) -> str:
    """Model-steps/s per dtype and conv path: one seed, S vmapped seeds, and their ratio."""
    lines = ["| dtype | conv path | 1 seed steps/s | S seeds: model-steps/s (ratio to 1 seed) |", "|---|---|---|---|"]
    for dt, run in results["runs"].items():
        for impl, r in run.get("conv", {}).items():
            one = r.get("single", {}).get("model_steps_per_second", float("nan"))
            multi = ", ".join(f"S={v['seeds']}: {v['model_steps_per_second']:.1f} ({v['model_steps_per_second'] / one:.2f}x)"
                              for k, v in r.items() if k.startswith("seeds"))
            lines.append(f"| {dt} | {impl} | {one:.1f} | {multi or '-'} |")
    return "\n".join(lines)


@with_devices
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0], default_preset="smoke")
    p.add_argument("--dtypes", default=None, help="comma-separated compute dtypes (default: float32 on CPU, "
                                                   "float32,bfloat16 on GPU)")
    p.add_argument("--seeds", default="3", help="comma-separated seed counts S to also train vmapped "
                                               "(default 3; '' for none)")
    p.add_argument("--conv-impls", default="xla,patches",
                   help="comma-separated conv paths to time (WorldModelConfig.conv_impl: xla, patches)")
    p.add_argument("--scan-unroll", type=int, default=None, help="WorldModelConfig.scan_unroll (observe scan)")
    p.add_argument("--chunks", type=int, default=None, help="timed chunks per configuration (default: preset's)")
    p.add_argument("--no-compare", action="store_true",
                   help="skip the host-loop timing (scan vs loop comparison of the xla path)")
    p.add_argument("--no-imagine", action="store_true", help="skip the imagination latency")
    p.add_argument("--chunk", type=int, default=None, help="training steps per timed chunk (default: preset's)")
    p.add_argument("--profile", default="",
                   help="comma-separated configurations <dtype>_<conv path>_s<seeds> (e.g. bfloat16_xla_s1, "
                        "float32_patches_s3) or 'all': a jax.profiler trace of one more chunk of each "
                        "(DIR/profile/<name>/) and its optimised HLO (DIR/hlo/<name>.txt); a short --chunk "
                        "keeps the trace small")
    args = p.parse_args(argv)
    pre = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out, args, on_change="history")
    dtypes = args.dtypes.split(",") if args.dtypes else (
        ["float32"] if jax.default_backend() == "cpu" else ["float32", "bfloat16"])
    impls = [x for x in args.conv_impls.split(",") if x]
    seed_counts = [int(x) for x in args.seeds.split(",") if x]
    bad = [x for x in impls if x not in ("xla", "patches")] + [d for d in dtypes if d not in ("float32", "bfloat16")]
    if bad or not impls or any(s < 2 for s in seed_counts) or min(args.chunks or 1, args.chunk or 1) < 1:
        p.error(f"bad --conv-impls / --dtypes {bad or ''} (conv paths: xla, patches; dtypes: float32, bfloat16), "
                "or a --seeds count < 2, or --chunks / --chunk < 1")
    chunks = args.chunks or pre["chunks"]
    chunk = args.chunk or pre["chunk"]
    profiled = set(x for x in args.profile.split(",") if x)
    traj = random_dataset(pre["n"], pre["t"], pre["image"], args.seed)
    results = {"preset": args.preset, "device": device_info(), "image_size": pre["image"],
               "batch": [pre["batch"], pre["length"]], "imagination": {"latents": pre["latents"], "horizon": HORIZON},
               "runs": {}}
    save = lambda: write_json(out / "bench_world_model.json", results)   # partial results survive a time-out
    for dt in dtypes:
        over = {"compute_dtype": dt, **({"scan_unroll": args.scan_unroll} if args.scan_unroll else {})}
        base = world_model_preset(pre["arch"], (("image", (pre["image"],) * 2 + (3,), "uint8"),), ACTIONS, **over)
        tcfg = train_preset("paper", batch_size=pre["batch"], seq_len=pre["length"])
        data = sampler.device_dataset(base, traj)
        starts = sampler.valid_starts(traj.length)
        weights = jnp.asarray(failure_class_weights(base, traj.label))
        run = {"config": {"deter": base.deter, "stoch": base.stoch, "discrete": base.discrete,
                          "cnn_depth": base.cnn_depth, "hidden": base.hidden, "compute_dtype": dt,
                          "scan_unroll": base.scan_unroll}, "conv": {}}
        results["runs"][dt] = run
        for impl in impls:
            config = dataclasses.replace(base, conv_impl=impl)
            r = run["conv"][impl] = {}
            prof = lambda name: (out, name) if (name in profiled or "all" in profiled) else None
            scan = dataclasses.replace(tcfg, scan_chunk="scan")     # the GPU default, on every backend here
            r["single"] = bench_training(config, scan, data, starts, weights, chunk, chunks, prof(f"{dt}_{impl}_s1"))
            print(f"[{dt} {impl}] 1 seed: {r['single']['steps_per_second']:.2f} steps/s "
                  f"(compile {r['single']['compile_s']:.0f} s)", flush=True)
            save()
            for sd in seed_counts:
                v = r[f"seeds{sd}"] = bench_training_seeds(config, scan, traj, sd, chunk, chunks,
                                                           prof(f"{dt}_{impl}_s{sd}"))
                print(f"[{dt} {impl}] {sd} vmapped seeds: {v['steps_per_second']:.2f} steps/s = "
                      f"{v['model_steps_per_second']:.1f} model-steps/s "
                      f"({v['model_steps_per_second'] / r['single']['model_steps_per_second']:.2f}x one seed)", flush=True)
                save()
        first = run["conv"][impls[0]]["single"]
        run["train_scan"] = first
        if not args.no_compare:
            config = dataclasses.replace(base, conv_impl=impls[0])
            run["train_loop"] = bench_training(config, dataclasses.replace(tcfg, scan_chunk="loop"), data, starts,
                                               weights, chunk, chunks)
            run["scan_over_loop_speedup"] = first["steps_per_second"] / run["train_loop"]["steps_per_second"]
        auto = "scan" if jax.default_backend() != "cpu" else "loop"
        run["train"] = run.get(f"train_{auto}", first)
        if not args.no_imagine:
            params = init_train_state(base, tcfg, jax.random.PRNGKey(0))["params"]
            run["imagine"] = bench_imagination(base, params, pre["latents"], pre["repeats"])
        save()
        print(f"[{dt}] train {run['train']['steps_per_second']:.2f} steps/s "
              f"({run['train']['xla_flops_per_step'] / 1e9:.1f} GFLOP/step, "
              f"{100 * run['train']['fraction_of_bf16_peak']:.2f}% of bf16 peak)"
              + ("" if args.no_imagine else f"; imagine {HORIZON} x {pre['latents']}: "
                 f"{1e3 * run['imagine']['open_loop']['median_s']:.1f} ms (open loop), "
                 f"{1e3 * run['imagine']['policy']['median_s']:.1f} ms (policy)"), flush=True)
    results["table"] = conv_table(results)
    print(results["table"], flush=True)
    save()
    return results


if __name__ == "__main__":
    main()
