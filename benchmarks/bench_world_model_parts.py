"""Where a world-model training step spends its time: encoder, decoder + image loss, the RSSM
observe scan (each forward + backward alone), and the whole step with the observe scan unrolled
by 1 / 4 / 32 time steps; plus XLA's FLOP count of the step and the achieved TFLOP/s.

    python -m benchmarks.bench_world_model_parts --preset paper --out DIR

``paper`` = the Dubins configuration (128x128 RGB, deter 512, stoch 32, CNN depth 32, batch
16 x 32). Random data (speed does not depend on content). Writes DIR/bench_world_model_parts.json
after every measurement, so a time-out keeps what finished.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp

from benchmarks.bench_world_model import ACTIONS, random_dataset
from benchmarks._xla import xla_flops
from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.io import device_info, write_json
from unisafe_jax.world_model import (feat_dim, init_train_state, make_train_chunk, sampler, train_preset,
                                     world_model_preset)
from unisafe_jax.world_model import model as M
from unisafe_jax.world_model.train import train_step
from unisafe_jax.world_model import rssm

PRESETS = {
    "smoke": dict(arch="smoke", image=32, batch=4, length=8, reps=3, unrolls=(1, 4)),
    "quick": dict(arch="quick", image=64, batch=16, length=16, reps=5, unrolls=(1, 4, 16)),
    "paper": dict(arch="paper", image=128, batch=16, length=32, reps=10, unrolls=(1, 4, 32)),
}


def _median_time(fn, *args, reps: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), first


@with_devices
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0], default_preset="smoke")
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    p.add_argument("--unrolls", type=int, nargs="+", default=None, help="scan unrolls to time (default: preset's)")
    p.add_argument("--skip-train", action="store_true", help="time the parts only, not whole train steps")
    args = p.parse_args(argv)
    pre = dict(select_preset(PRESETS, args.preset))
    if args.unrolls:
        pre["unrolls"] = tuple(args.unrolls)
    out = ensure_out_dir(args.out, args, on_change="history")
    b, t, size = pre["batch"], pre["length"], pre["image"]
    config = world_model_preset(pre["arch"], (("image", (size, size, 3), "uint8"),), ACTIONS,
                                compute_dtype=args.dtype)
    key = jax.random.PRNGKey(args.seed)
    params = M.init_world_model(config, key)
    imgs = jax.random.randint(key, (b, t, size, size, 3), 0, 255).astype(jnp.uint8)
    act = jax.nn.one_hot(jax.random.randint(key, (b, t), 0, ACTIONS), ACTIONS)
    first = jnp.zeros((b, t), bool).at[:, 0].set(True)
    res = {"preset": args.preset, "device": device_info(), "dtype": args.dtype, "batch": [b, t], "image": size,
           "parts": {}}

    def record(name, fn, *a):
        med, first_s = _median_time(fn, *a, reps=pre["reps"])
        res["parts"][name] = {"median_ms": 1e3 * med, "compile_and_first_s": first_s, "gflop": xla_flops(fn, *a) / 1e9}
        print(f"{name:28s} {1e3 * med:9.2f} ms  (first {first_s:.1f} s)", flush=True)
        write_json(out / "bench_world_model_parts.json", res)

    enc = jax.jit(jax.grad(lambda pr, o: jnp.sum(M.encode(pr, config, {"image": o}))))
    record("encoder_fwd_bwd", enc, params, imgs)
    feat = jax.random.normal(key, (b, t, feat_dim(config)))

    def dec_loss(pr, f, o):
        r = M.decode(pr, config, f)["image"]
        return jnp.sum((r - o.astype(jnp.float32) / 255.0) ** 2)
    record("decoder_loss_fwd_bwd", jax.jit(jax.grad(dec_loss)), params, feat, imgs)
    # the same decoder through Flax's nn.ConvTranspose (lhs-dilated convs) instead of the sub-pixel form
    from unisafe_jax.world_model.networks import ConvDecoder
    flax_dec = ConvDecoder(config.cnn_depth, size, 3, config.cnn_kernel, config.cnn_min_res, M._dtype(config),
                           subpixel=False)
    dparams = flax_dec.init(key, feat[:1, 0])["params"]

    def flax_dec_loss(pr, f, o):
        r = flax_dec.apply({"params": pr}, f) + 0.5
        return jnp.sum((r - o.astype(jnp.float32) / 255.0) ** 2)
    record("decoder_loss_fwd_bwd_flax_convtranspose", jax.jit(jax.grad(flax_dec_loss)), dparams, feat, imgs)
    embed = jax.jit(lambda pr, o: M.encode(pr, config, {"image": o}))(params, imgs)
    for u in pre["unrolls"]:
        cfg_u = dataclasses.replace(config, scan_unroll=u)

        def obs_loss(pr, e, a, f, cfg=cfg_u):
            post, prior = rssm.observe_embed(pr, cfg, e, a, f, jax.random.PRNGKey(1))
            return jnp.sum(rssm.get_feat(post)) + jnp.sum(rssm.kl_divergence(cfg, post, prior))
        record(f"observe_scan_fwd_bwd_unroll{u}", jax.jit(jax.grad(obs_loss)), params, embed, act, first)
    traj = random_dataset(max(2 * b, 32), max(t + 8, 64), size, args.seed)
    starts = sampler.valid_starts(traj.length)
    weights = jnp.asarray(M.failure_class_weights(config, traj.label))
    for u in () if args.skip_train else pre["unrolls"]:
        cfg_u = dataclasses.replace(config, scan_unroll=u)
        tcfg = train_preset("paper", batch_size=b, seq_len=t, scan_chunk="scan")
        data = sampler.device_dataset(cfg_u, traj)
        state = init_train_state(cfg_u, tcfg, key)
        step = make_train_chunk(cfg_u, tcfg, 1)
        chunk = make_train_chunk(cfg_u, tcfg, 10)
        one = jax.jit(lambda s, d, st, w, c=cfg_u, tc=tcfg: train_step(c, tc, s, d, st, w))
        gflop = xla_flops(one, state, data, starts, weights) / 1e9
        state, _ = jax.block_until_ready(step(state, data, starts, weights))
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(chunk(state, data, starts, weights))
        first_s = time.perf_counter() - t0
        ts = []
        for _ in range(max(2, pre["reps"] // 3)):
            t0 = time.perf_counter()
            state, _ = jax.block_until_ready(chunk(state, data, starts, weights))
            ts.append((time.perf_counter() - t0) / 10)
        med = statistics.median(ts)
        res["parts"][f"train_step_unroll{u}"] = {"median_ms": 1e3 * med, "steps_per_second": 1 / med,
                                                 "compile_and_first_s": first_s, "gflop": gflop,
                                                 "tflop_per_s": gflop / med / 1e3}
        print(f"train_step_unroll{u:<17d} {1e3 * med:9.2f} ms  {1 / med:7.2f} steps/s  {gflop / med / 1e3:6.2f} TFLOP/s",
              flush=True)
        write_json(out / "bench_world_model_parts.json", res)
    return res


if __name__ == "__main__":
    main()
