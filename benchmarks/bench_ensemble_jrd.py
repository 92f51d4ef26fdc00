"""Ensemble + log-JRD throughput, batch-1 latency, FLOPs and accuracy of bf16 / TF32 vs float32.

    python -m benchmarks.bench_ensemble_jrd --preset paper --out results/bench_ensemble_jrd

One query = all K members applied to one input x (d_in) plus the closed-form log JRD of their
K Gaussians (d_out), as log |JRD| (``negative="abs"``, the pipeline's score; the floored form is
uninformative on trained ensembles, whose JRD is mostly negative). Modes: ``f32`` (float32, precision HIGHEST), ``tf32`` (float32 operands,
TF32 matmuls on GPUs that have them; same as f32 on CPU) and ``bf16`` (bf16 operands, float32
accumulation, LayerNorm and JRD). Writes ``bench_ensemble_jrd.json``.
"""

from __future__ import annotations

import dataclasses
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.io import device_info, write_json
from unisafe_jax.uncertainty.ensemble import (EnsembleConfig, ensemble_apply_logvar, inference_params,
                                              init_ensemble, pad_ensemble)
from unisafe_jax.uncertainty.jrd import log_jrd_from_logvar

PRESETS = {
    "smoke": dict(num_members=2, d_in=32, d_out=16, batches=(1, 64), acc_batch=64, min_time=0.2,
                  train_steps=200),
    "quick": dict(num_members=5, d_in=1536 + 7, d_out=512, batches=(1, 64, 256), acc_batch=128, min_time=1.0,
                  train_steps=0),  # training at paper sizes is GPU work
    "paper": dict(num_members=5, d_in=1536 + 7, d_out=512, batches=(1, 256, 4096, 16384, 65536),
                  acc_batch=4096, min_time=2.0, train_steps=3000),
}
MODES = ("f32", "tf32", "bf16", "tf32_pad64", "bf16_pad64")
_PRECISION = {"f32": "highest", "tf32": "tensorfloat32", "bf16": "default"}


class Query:
    """``q(params, x) -> log JRD (B,)`` for one mode; ``*_pad64`` zero-pads d_in and the hidden
    widths to multiples of 64 first (exactly the same function, see ``pad_ensemble``)."""

    def __init__(self, config: EnsembleConfig, mode: str, negative: str = "abs"):
        base = mode.split("_")[0]
        self.pad = mode.endswith("_pad64")
        self.config = dataclasses.replace(config, compute_dtype="bfloat16" if base == "bf16" else "float32")
        precision = _PRECISION[base]
        cfg = dataclasses.replace(self.config, pad_multiple=64) if self.pad else self.config

        def query(params, x):
            with jax.default_matmul_precision(precision):
                mean, logvar = ensemble_apply_logvar(params, cfg, x)
                return log_jrd_from_logvar(mean, logvar, negative=negative)
        self.jitted = jax.jit(query)
        self._cache = {}

    def prepare(self, params):
        """Padded (``*_pad64``) and bf16-stored kernels (bf16 modes), cached per params object."""
        pid = id(params)
        if pid not in self._cache:
            prepared = pad_ensemble(params, self.config, 64)[0] if self.pad else params
            self._cache[pid] = (params, inference_params(prepared, self.config))
        return self._cache[pid][1]

    def __call__(self, params, x):
        return self.jitted(self.prepare(params), x)


NEGATIVE = "abs"   # log |JRD|, the score UNISafe uses (experiments._dubins_pipeline.JRD_METHOD)


def make_query(config: EnsembleConfig, mode: str) -> Query:
    return Query(config, mode, NEGATIVE)


def perturbed_members(config: EnsembleConfig, key, spread: float):
    """Members = one random init + ``spread`` x (an independent init): controls disagreement."""
    k1, k2 = jax.random.split(key)
    base = init_ensemble(config, k1)
    other = init_ensemble(config, k2)
    members = jax.tree.map(lambda b, o: b[:1] + spread * o, base.members, other.members)
    return base.replace(members=members)


def _dot_count(hlo: str) -> dict:
    return {"dot": len(re.findall(r"\bdot\(", hlo)),
            "gemm_custom_calls": len(re.findall(r"custom_call_target=\"__cublas\$(?:lt\$)?matmul|"
                                                r"custom_call_target=\"__cublas\$gemm", hlo)),
            "batched_dot_or_gemm": len(re.findall(r"lhs_batch_dims=\{0\}", hlo))}


def time_throughput(fn, params, x, min_time: float) -> dict:
    jax.block_until_ready(fn(params, x))
    jax.block_until_ready(fn(params, x))
    n, elapsed = 1, 0.0
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            out = fn(params, x)
        jax.block_until_ready(out)
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time or n >= 1 << 14:
            break
        n *= 2
    return {"calls": n, "seconds_per_call": elapsed / n, "queries_per_s": x.shape[0] * n / elapsed}


def time_latency(fn, params, x, reps: int) -> dict:
    for _ in range(5):
        jax.block_until_ready(fn(params, x))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, x))
        ts.append(time.perf_counter() - t0)
    ts = np.asarray(ts) * 1e3
    return {"median_ms": float(np.median(ts)), "p10_ms": float(np.percentile(ts, 10)),
            "p90_ms": float(np.percentile(ts, 90)), "reps": reps}


def accuracy(config: EnsembleConfig, key, batch: int) -> list[dict]:
    """log-JRD of each mode vs float32-HIGHEST for random members = base + spread x noise."""
    fns = {m: make_query(config, m) for m in MODES}  # noqa: the pad modes double-check exactness
    rows = []
    for spread in (1e-3, 1e-2, 1e-1, 1.0):
        params = perturbed_members(config, key, spread)
        x = jax.random.normal(jax.random.fold_in(key, 7), (batch, config.d_in))
        row, _ = _compare(fns, params, x)
        rows.append({"member_spread": spread, **row})
    return rows


def _compare(fns, params, x, ref_thr=None) -> tuple[dict, float]:
    from scipy.stats import spearmanr

    ref = np.asarray(fns["f32"](params, x), np.float64)
    thr = float(np.quantile(ref, 0.95)) if ref_thr is None else ref_thr
    row = {"ref_log_jrd_median": float(np.median(ref)),
           "ref_log_jrd_p05_p95": [float(np.quantile(ref, 0.05)), float(np.quantile(ref, 0.95))]}
    above = ref > np.log(1e-6) + 1.0  # away from the floor (negative / ~0 JRD)
    for m in fns:
        if m == "f32":
            continue
        got = np.asarray(fns[m](params, x), np.float64)
        err = np.abs(got - ref)
        row[m] = {"max_abs_err": float(err.max()), "median_abs_err": float(np.median(err)),
                  "max_abs_err_off_floor": float(err[above].max()) if above.any() else None,
                  "spearman": float(spearmanr(got, ref).statistic),
                  "flips_at_threshold": float(np.mean((got > thr) != (ref > thr)))}
    return row, thr


def accuracy_trained(config: EnsembleConfig, key, batch: int, steps: int) -> dict:
    """Train the ensemble briefly on a synthetic smooth map; compare modes on ID and OOD inputs.

    Trained members are far apart in weight space but agree on ID inputs: the realistic regime.
    The threshold is the f32 95% quantile on ID inputs (a stand-in for epsilon_hat).
    """
    from unisafe_jax.uncertainty.ensemble import train_ensemble

    k_a, k_b, k_x, k_t, k_o = jax.random.split(key, 5)
    a = jax.random.normal(k_a, (config.d_in, 64)) / np.sqrt(config.d_in)
    b = jax.random.normal(k_b, (64, config.d_out)) / 8.0
    target = lambda x: jnp.tanh(x @ a) @ b
    m = 20_000
    x = jax.random.normal(k_x, (m, config.d_in))
    y = target(x) + 0.05 * jax.random.normal(k_t, (m, config.d_out))
    cfg = dataclasses.replace(config, num_steps=steps, chunk_steps=max(1, min(500, steps)), batch_size=256)
    with jax.default_matmul_precision("tensorfloat32"):
        params, metrics = train_ensemble(cfg, key, np.asarray(x), np.asarray(y), progress=False)
    fns = {mo: make_query(config, mo) for mo in MODES}
    x_id = jax.random.normal(k_o, (batch, config.d_in))
    x_ood = 3.0 * jax.random.normal(jax.random.fold_in(k_o, 1), (batch, config.d_in))
    id_row, thr = _compare(fns, params, x_id)
    ood_row, _ = _compare(fns, params, x_ood, thr)
    return {"train_steps": steps, "final_train_nll": metrics["final_loss"], "threshold": thr,
            "id": id_row, "ood_x3": ood_row}


@with_devices
def main(argv=None):
    parser = base_parser(__doc__.splitlines()[0], default_preset="quick")
    parser.add_argument("--peak-bf16", type=float, default=989e12, help="dense bf16 matmul peak, FLOP/s (H100 SXM)")
    parser.add_argument("--peak-tf32", type=float, default=494e12, help="dense TF32 matmul peak, FLOP/s (H100 SXM)")
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES,
                        help="f32 = float32 HIGHEST (slow on GPU; the accuracy reference)")
    parser.add_argument("--batches", nargs="+", type=int, default=None)
    parser.add_argument("--latency-reps", type=int, default=300)
    parser.add_argument("--skip-trained", action="store_true", help="skip the trained-ensemble accuracy check")
    args = parser.parse_args(argv)
    p = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out, args, on_change="history")
    config = EnsembleConfig(num_members=p["num_members"], d_in=p["d_in"], d_out=p["d_out"])
    flops = config.flops_per_query()
    key = jax.random.PRNGKey(args.seed)
    params = perturbed_members(config, key, 0.1)
    batches = tuple(args.batches or p["batches"])
    on_gpu = jax.default_backend() == "gpu"
    peak = {"f32": args.peak_tf32 / 8 if on_gpu else None, "tf32": args.peak_tf32, "bf16": args.peak_bf16}
    peak.update({"tf32_pad64": peak["tf32"], "bf16_pad64": peak["bf16"]})
    results = {"device": device_info(), "preset": args.preset, "config": dataclasses.asdict(config),
               "flops_per_query": flops, "gflop_per_query": flops / 1e9,
               "peaks_flop_per_s": {"bf16": args.peak_bf16, "tf32": args.peak_tf32,
                                    "f32_assumed": peak["f32"]}, "modes": {}}
    for mode in args.modes:
        fn = make_query(config, mode)
        x1 = jax.random.normal(key, (1, config.d_in))
        hlo = fn.jitted.lower(fn.prepare(params), x1).compile().as_text()
        entry = {"hlo_matmuls": _dot_count(hlo), "throughput": [],
                 "batch1_latency": time_latency(fn, params, x1, args.latency_reps)}
        for b in batches:
            x = jax.random.normal(jax.random.fold_in(key, b), (b, config.d_in))
            t = time_throughput(fn, params, x, p["min_time"])
            t["batch"] = b
            t["tflop_per_s"] = t["queries_per_s"] * flops / 1e12
            if peak[mode] and on_gpu:
                t["fraction_of_peak"] = t["tflop_per_s"] * 1e12 / peak[mode]
            entry["throughput"].append(t)
            print(f"{mode:10s} batch {b:6d}: {t['queries_per_s']:12.1f} q/s  {t['tflop_per_s']:7.2f} TFLOP/s", flush=True)
        print(f"{mode:10s} batch-1 latency {entry['batch1_latency']['median_ms']:.3f} ms", flush=True)
        results["modes"][mode] = entry
        write_json(out / "bench_ensemble_jrd.json", results)
    results["accuracy_vs_f32"] = accuracy(config, jax.random.fold_in(key, 1), p["acc_batch"])
    write_json(out / "bench_ensemble_jrd.json", results)
    if p["train_steps"] > 0 and not args.skip_trained:
        results["accuracy_trained_vs_f32"] = accuracy_trained(config, jax.random.fold_in(key, 2), p["acc_batch"],
                                                              p["train_steps"])
        write_json(out / "bench_ensemble_jrd.json", results)
        tr = results["accuracy_trained_vs_f32"]
        for part in ("id", "ood_x3"):
            print("trained", part, "median logJRD", round(tr[part]["ref_log_jrd_median"], 3),
                  "bf16:", {k: round(v, 4) for k, v in tr[part]["bf16"].items() if v is not None})
    for row in results["accuracy_vs_f32"]:
        print("spread", row["member_spread"], "median logJRD", round(row["ref_log_jrd_median"], 3),
              "bf16 median err", round(row["bf16"]["median_abs_err"], 4), "spearman", round(row["bf16"]["spearman"], 4))
    return results


if __name__ == "__main__":
    main()
