"""Every benchmark in one run, one JSON: ``python -m benchmarks.suite --preset {smoke,quick,paper} --out DIR``.

Runs the benchmark modules in order (``--only`` picks some), each writing its own JSON under
``DIR/<name>/``, and gathers them into ``DIR/suite.json`` after each one (so a time-out keeps what
finished). ``--budget-s`` skips the benchmarks that would start after that many seconds. A
benchmark that fails is recorded with its error and the suite goes on. The PyTorch anchors
(``ensemble_jrd_torch``, ``world_model_torch``) run only where torch is installed. When an MJX
benchmark is selected, MJX's CPU settings (``configure_mjx_cpu``: one XLA CPU thread, no fusion
emitters) apply to the whole process, as they must be set before JAX starts.
"""

from __future__ import annotations

import importlib
import time
import traceback

from unisafe_jax.cli import base_parser, ensure_out_dir
from unisafe_jax.io import device_info, read_json, write_json

# name -> (module, extra argv for --preset paper / other presets, JSON it writes)
BENCHMARKS = {
    "groundtruth": ("benchmarks.bench_groundtruth", [], "bench_groundtruth.json"),
    "world_model": ("benchmarks.bench_world_model", ["--seeds", "3"], "bench_world_model.json"),
    "world_model_parts": ("benchmarks.bench_world_model_parts", ["--skip-train"], "bench_world_model_parts.json"),
    "world_model_torch": ("benchmarks.bench_world_model_torch", [], "bench_world_model_torch.json"),
    "ensemble_jrd": ("benchmarks.bench_ensemble_jrd", ["--skip-trained"], "bench_ensemble_jrd.json"),
    "ensemble_jrd_torch": ("benchmarks.bench_ensemble_jrd_torch", [], "bench_ensemble_jrd_torch.json"),
    "grid_uncertainty": ("benchmarks.bench_grid_uncertainty", [], "bench_grid_uncertainty.json"),
    "reachability": ("benchmarks.bench_reachability", [], "bench_reachability.json"),
    "render": ("benchmarks.bench_render", [], "bench_render.json"),
    "blocks_env": ("benchmarks.bench_blocks_env", [], "bench_blocks_env.json"),
    "blocks_filter": ("benchmarks.bench_blocks_filter", [], "bench_blocks_filter.json"),
    "scaling": ("benchmarks.bench_scaling", [], "bench_scaling.json"),
}
TORCH = {"world_model_torch", "ensemble_jrd_torch"}
MJX = {"blocks_env", "blocks_filter", "scaling"}     # run MuJoCo MJX: need unisafe_jax.envs.blocks.cpu settings


def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0], default_preset="smoke")
    p.add_argument("--only", nargs="+", choices=list(BENCHMARKS), default=None, help="benchmarks to run (default: all)")
    p.add_argument("--budget-s", type=float, default=None, help="start no benchmark after this many seconds")
    args = p.parse_args(argv)
    if args.budget_s is not None and not args.budget_s > 0:
        p.error(f"--budget-s must be > 0 seconds (a budget of {args.budget_s} would run nothing)")
    names = args.only or list(BENCHMARKS)
    if MJX & set(names):      # before device_info() starts JAX; on a CPU the whole suite then runs one XLA thread
        from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
        configure_mjx_cpu()
    out = ensure_out_dir(args.out, args, on_change="history")
    suite = {"preset": args.preset, "device": device_info(), "results": {}, "skipped": {}, "errors": {}}
    t0 = time.perf_counter()
    for name in names:
        module, extra, fname = BENCHMARKS[name]
        if args.budget_s is not None and time.perf_counter() - t0 > args.budget_s:
            suite["skipped"][name] = f"over the {args.budget_s:.0f} s budget"
            continue
        if name in TORCH:
            try:
                import torch  # noqa: F401
            except ImportError:
                suite["skipped"][name] = "torch is not installed"
                continue
        sub = out / name
        t = time.perf_counter()
        print(f"[suite] {name} ...", flush=True)
        try:
            devices = [] if args.devices is None else ["--devices", str(args.devices)]
            importlib.import_module(module).main(["--preset", args.preset, "--out", str(sub), "--seed", str(args.seed)]
                                                 + devices + extra)
            suite["results"][name] = {"seconds": time.perf_counter() - t, **read_json(sub / fname)}
        except Exception as e:  # noqa: BLE001 -- one broken benchmark must not lose the others
            suite["errors"][name] = {"error": repr(e), "traceback": traceback.format_exc()[-2000:]}
        write_json(out / "suite.json", suite)
    suite["total_seconds"] = time.perf_counter() - t0
    write_json(out / "suite.json", suite)
    print(f"[suite] {len(suite['results'])} ran, {len(suite['skipped'])} skipped, {len(suite['errors'])} failed "
          f"-> {out / 'suite.json'}")
    return suite


if __name__ == "__main__":
    main()
