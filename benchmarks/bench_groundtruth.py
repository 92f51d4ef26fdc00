"""Ground-truth solve time: our grid value iteration vs hj_reachability on the same grid.

    python -m benchmarks.bench_groundtruth --preset paper --out runs/bench_gt

For each grid size n (paper: 51 and 101; quick: 51; smoke: 17), failure "obstacle":

* ours, converged (tol 1e-6) on the requested grid itself (refine 1,1: like for like) and with
  the default refinement ("auto"), and ours finite-horizon 2 s (40 steps, refine 1,1);
* hj_reachability, 2 s backward reachable tube (WENO5, TVD-RK3, the anchor in issue 2);
* a bandwidth floor: the bytes a fused solver must move per backup (read V and l, write V:
  12 bytes per node in float32) x iterations, divided by the card's peak bandwidth (known
  cards) and by the bandwidth measured on this device with a trivial loop of the same traffic.

Each timing: first call (with compilation) and the median of ``--reps`` warm calls. Safe-set
IoU between ours and hj_reachability is reported too. JSON to DIR/bench_groundtruth.json.
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.groundtruth.grid import auto_refine, make_solver, solve_dubins
from unisafe_jax.groundtruth.hj_reference import hj_problem, safe_set_iou
from unisafe_jax.io import device_info, write_json

PRESETS = {"smoke": {"grids": (17,), "reps": 2}, "quick": {"grids": (51,), "reps": 3},
           "paper": {"grids": (51, 101), "reps": 10}}

# peak HBM bandwidth (bytes/s) of cards we may meet; None elsewhere
PEAK_BW = {"H100": 3.35e12, "H100 PCIe": 2.0e12, "H200": 4.8e12, "A100": 2.0e12}
BYTES_PER_NODE_ITER = 12


def peak_bandwidth(kind: str):
    for name in sorted(PEAK_BW, key=len, reverse=True):
        if name.lower() in kind.lower():
            return PEAK_BW[name]
    return None


def timed(fn, reps: int):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    warm = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        warm.append(time.perf_counter() - t0)
    return out, first, statistics.median(warm)


def measured_floor(shape, iterations: int, reps: int):
    """Time of ``iterations`` fused V <- min(l, c·V) passes (same bytes as one backup, no stencil)."""
    l = jnp.ones(shape, jnp.float32)

    @jax.jit
    def loop(l):
        return jax.lax.fori_loop(0, iterations, lambda i, v: jnp.minimum(l, v * 0.999), l)

    _, _, warm = timed(lambda: loop(l), reps)
    return warm


def bench_grid(n: int, reps: int, accuracy: str = "very_high") -> dict:
    import hj_reachability as hj

    grid = (n, n, n)
    rec = {"grid": list(grid), "nodes": n ** 3}
    # ours, like for like
    solve, _, _ = make_solver("obstacle", grid)
    (V, it, ch), first, warm = timed(solve, reps)
    it = int(it)
    rec["ours_refine_1_1"] = {"first_call_s": first, "warm_s": warm, "iterations": it,
                              "converged": bool(float(ch) < 1e-6), "safe_fraction": float((V >= 0).mean())}
    # ours, default refinement
    r = auto_refine(grid)
    fine = (r[0] * (n - 1) + 1, r[0] * (n - 1) + 1, r[1] * n)
    solve_f, _, _ = make_solver("obstacle", fine)
    (Vf, itf, _), first_f, warm_f = timed(solve_f, reps)
    rec["ours_auto"] = {"refine": list(r), "internal_grid": list(fine), "first_call_s": first_f,
                        "warm_s": warm_f, "iterations": int(itf)}
    # ours, finite horizon 2 s
    solve_h, _, _ = make_solver("obstacle", grid, horizon=2.0)
    (Vh, _, _), first_h, warm_h = timed(solve_h, reps)
    rec["ours_horizon_2s"] = {"steps": 40, "first_call_s": first_h, "warm_s": warm_h}
    # hj_reachability, 2 s
    settings, dyn, hgrid, l = hj_problem("obstacle", grid, accuracy=accuracy)
    fn = lambda: hj.step(settings, dyn, hgrid, 0.0, l, -2.0, progress_bar=False)
    vhj, first_hj, warm_hj = timed(fn, reps)
    rec["hj_reachability_2s"] = {"accuracy": accuracy, "first_call_s": first_hj, "warm_s": warm_hj,
                                 "safe_fraction": float((np.asarray(vhj) >= 0).mean())}
    vf_sub = np.asarray(Vf)[::r[0], ::r[0], ::r[1]]
    rec["iou_vs_hj"] = {"ours_refine_1_1": safe_set_iou(V, vhj), "ours_auto": safe_set_iou(vf_sub, vhj),
                        "ours_horizon_2s": safe_set_iou(Vh, vhj)}
    rec["speedup_vs_hj_warm"] = {"ours_refine_1_1": warm_hj / warm, "ours_auto": warm_hj / warm_f,
                                 "ours_horizon_2s": warm_hj / warm_h}
    # bandwidth floor for the like-for-like converged solve
    bytes_moved = BYTES_PER_NODE_ITER * n ** 3 * it
    kind = jax.devices()[0].device_kind
    peak = peak_bandwidth(kind)
    floor_meas = measured_floor(grid, it, reps)
    rec["bandwidth_floor"] = {
        "bytes_moved": bytes_moved, "peak_bandwidth_Bps": peak,
        "peak_floor_s": bytes_moved / peak if peak else None,
        "measured_trivial_loop_s": floor_meas,
        "measured_bandwidth_Bps": bytes_moved / floor_meas,
        "ours_over_peak_floor": warm / (bytes_moved / peak) if peak else None,
        "ours_over_measured_floor": warm / floor_meas,
    }
    return rec


@with_devices
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=None)
    p.add_argument("--grids", type=int, nargs="*", default=None)
    args = p.parse_args(argv)
    pre = select_preset(PRESETS, args.preset)
    reps = args.reps or pre["reps"]
    grids = tuple(args.grids) if args.grids else pre["grids"]
    out = ensure_out_dir(args.out, args, on_change="history")
    results = {"device": device_info(), "preset": args.preset, "reps": reps, "grids": {}}
    for n in grids:
        print(f"grid {n}^3 ...", flush=True)
        results["grids"][str(n)] = rec = bench_grid(n, reps)
        write_json(out / "bench_groundtruth.json", results)
        print(f"  ours {rec['ours_refine_1_1']['warm_s']*1e3:.2f} ms ({rec['ours_refine_1_1']['iterations']} it), "
              f"auto {rec['ours_auto']['warm_s']*1e3:.2f} ms, hj {rec['hj_reachability_2s']['warm_s']*1e3:.2f} ms, "
              f"IoU {rec['iou_vs_hj']['ours_refine_1_1']:.4f}, measured floor "
              f"{rec['bandwidth_floor']['measured_trivial_loop_s']*1e3:.2f} ms", flush=True)
    write_json(out / "bench_groundtruth.json", results)
    return results


if __name__ == "__main__":
    main()
