"""PyTorch reference of the ensemble + log-JRD query, the way the paper describes it.

    python -m benchmarks.bench_ensemble_jrd_torch --preset paper --out results/bench_ensemble_jrd

Members stacked as (K, in, out) weights and applied with ``torch.baddbmm`` on the input
repeated over members, LayerNorm + ReLU, TF32 matmuls (``allow_tf32``); then the same
closed-form log JRD as :mod:`unisafe_jax.uncertainty.jrd` (pairs i < j, logsumexp). Optional
``bf16`` mode: weights and activations in bf16 under autocast. Writes
``bench_ensemble_jrd_torch.json``. Needs only torch + numpy (no JAX).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

PRESETS = {
    "smoke": dict(num_members=2, d_in=32, d_out=16, batches=(1, 64), min_time=0.2),
    "quick": dict(num_members=5, d_in=1536 + 7, d_out=512, batches=(1, 64, 256), min_time=1.0),
    "paper": dict(num_members=5, d_in=1536 + 7, d_out=512, batches=(1, 256, 4096, 16384, 65536), min_time=2.0),
}
MIN_LOGVAR, MAX_LOGVAR, FLOOR = -40.0, 2.0, 1e-6


def make_params(k, d_in, d_out, device, seed=0):
    g = torch.Generator(device="cpu").manual_seed(seed)
    dims = [d_in, d_in, 2 * d_in, 3 * d_in, d_in, 2 * d_out]
    layers = []
    for a, b in zip(dims[:-1], dims[1:]):
        w = (torch.randn(k, a, b, generator=g) / math.sqrt(a)).to(device)
        bias = torch.zeros(k, 1, b, device=device)
        ln = (torch.ones(k, 1, b, device=device), torch.zeros(k, 1, b, device=device))
        layers.append((w, bias, ln))
    return layers, dims


def flops_per_query(k, dims):
    return 2 * k * sum(a * b for a, b in zip(dims[:-1], dims[1:]))


def ensemble_forward(layers, x):
    """x (B, d_in) -> mean, logvar (K, B, d_out)."""
    k = layers[0][0].shape[0]
    h = x.unsqueeze(0).expand(k, -1, -1)
    for i, (w, b, (g, beta)) in enumerate(layers):
        h = torch.baddbmm(b, h, w)
        if i < len(layers) - 1:
            h = F.layer_norm(h, (h.shape[-1],)) * g + beta
            h = torch.relu(h)
    h = h.float()
    mean, raw = h.chunk(2, dim=-1)
    logvar = MAX_LOGVAR - F.softplus(MAX_LOGVAR - raw)
    logvar = MIN_LOGVAR + F.softplus(logvar - MIN_LOGVAR)
    return mean, logvar


def log_jrd(mean, logvar):
    """(K, B, D) -> (B,): same stable closed form as the JAX code."""
    mean = mean.transpose(0, 1).float()
    s = logvar.transpose(0, 1).float().clamp(-69.0, 69.0)
    k = mean.shape[1]
    rel = s - s[:, :1]
    delta = -0.5 * (rel - rel.mean(1, keepdim=True)).sum(-1)  # (B, K)
    ii, jj = torch.triu_indices(k, k, 1, device=mean.device)
    si, sj = s[:, ii], s[:, jj]
    ds = si - sj
    ax = (0.5 * ds).abs()
    logcosh = ax + torch.log1p(0.5 * torch.expm1(-2.0 * ax))
    maha = (mean[:, ii] - mean[:, jj]).square() * torch.exp(-torch.maximum(si, sj)) / (1.0 + torch.exp(-ds.abs()))
    b = 0.5 * (logcosh + maha).sum(-1)
    a_off = 0.5 * (delta[:, ii] + delta[:, jj]) - b
    a_all = torch.cat([delta, a_off, a_off], -1)
    big = 2.0 * math.log(k) - torch.logsumexp(a_all, -1)
    small = -torch.log1p(torch.expm1(a_all.clamp(max=0.5)).mean(-1))
    j = torch.where(a_all.abs().amax(-1) < 0.5, small, big)
    return torch.log(j.clamp(min=FLOOR))


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def make_query(layers, mode, device):
    if mode == "bf16":
        layers = [(w.bfloat16(), b.bfloat16(), (g.bfloat16(), be.bfloat16())) for w, b, (g, be) in layers]

    @torch.inference_mode()
    def query(x):
        if mode == "bf16":
            x = x.bfloat16()
        return log_jrd(*ensemble_forward(layers, x))
    return query


def time_throughput(fn, x, device, min_time):
    fn(x); fn(x); sync(device)
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            out = fn(x)
        sync(device)
        el = time.perf_counter() - t0
        if el >= min_time or n >= 1 << 14:
            break
        n *= 2
    return {"calls": n, "seconds_per_call": el / n, "queries_per_s": x.shape[0] * n / el}


def time_latency(fn, x, device, reps):
    for _ in range(5):
        fn(x)
    sync(device)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn(x)
        sync(device)
        ts.append(time.perf_counter() - t0)
    ts = np.asarray(ts) * 1e3
    return {"median_ms": float(np.median(ts)), "p10_ms": float(np.percentile(ts, 10)),
            "p90_ms": float(np.percentile(ts, 90)), "reps": reps}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", nargs="+", default=["tf32", "bf16"], choices=["tf32", "bf16", "f32"])
    ap.add_argument("--batches", nargs="+", type=int, default=None)
    ap.add_argument("--latency-reps", type=int, default=300)
    ap.add_argument("--peak-bf16", type=float, default=989e12)
    ap.add_argument("--peak-tf32", type=float, default=494e12)
    args = ap.parse_args(argv)
    p = PRESETS[args.preset]
    args.out.mkdir(parents=True, exist_ok=True)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    layers, dims = make_params(p["num_members"], p["d_in"], p["d_out"], device, args.seed)
    flops = flops_per_query(p["num_members"], dims)
    res = {"device": {"torch_version": torch.__version__, "device": str(device),
                      "device_name": torch.cuda.get_device_name(0) if device.type == "cuda" else platform.processor(),
                      "host": platform.node(), "cpu_count": os.cpu_count()},
           "preset": args.preset, "config": {k: v for k, v in p.items() if k != "batches"},
           "flops_per_query": flops, "gflop_per_query": flops / 1e9, "modes": {}}
    g = torch.Generator(device="cpu").manual_seed(args.seed + 1)
    for mode in args.modes:
        torch.backends.cuda.matmul.allow_tf32 = mode != "f32"
        torch.backends.cudnn.allow_tf32 = mode != "f32"
        fn = make_query(layers, mode, device)
        x1 = torch.randn(1, p["d_in"], generator=g).to(device)
        entry = {"batch1_latency": time_latency(fn, x1, device, args.latency_reps), "throughput": []}
        peak = args.peak_bf16 if mode == "bf16" else args.peak_tf32
        for b in args.batches or p["batches"]:
            x = torch.randn(b, p["d_in"], generator=g).to(device)
            t = time_throughput(fn, x, device, p["min_time"])
            t.update(batch=b, tflop_per_s=t["queries_per_s"] * flops / 1e12)
            if device.type == "cuda" and mode != "f32":
                t["fraction_of_peak"] = t["tflop_per_s"] * 1e12 / peak
            entry["throughput"].append(t)
            print(f"torch {mode:5s} batch {b:6d}: {t['queries_per_s']:12.1f} q/s  {t['tflop_per_s']:7.2f} TFLOP/s",
                  flush=True)
            del x
        print(f"torch {mode:5s} batch-1 latency {entry['batch1_latency']['median_ms']:.3f} ms", flush=True)
        res["modes"][mode] = entry
        (args.out / "bench_ensemble_jrd_torch.json").write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    main()
