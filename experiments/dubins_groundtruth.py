"""Ground-truth Dubins safety value by grid value iteration.

    python -m experiments.dubins_groundtruth --failure obstacle --grid 51 --out runs/gt_obstacle

Writes DIR/groundtruth.npz (value (nx, ny, nθ), x, y, theta, actions, meta), DIR/groundtruth.json
(solve_seconds (warm), compile_and_solve_seconds, iterations, grid, failure, safe_fraction, ...)
and DIR/value_slices.png.
"""

from __future__ import annotations

import jax
from tqdm.auto import tqdm

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.envs.dubins import FAILURES
from unisafe_jax.groundtruth.grid import solve_dubins
from unisafe_jax.io import device_info, write_json

PRESETS = {"smoke": {"grid": 17}, "quick": {"grid": 51}, "paper": {"grid": 101}}


def parse_refine(text: str):
    if text == "auto":
        return "auto"
    try:
        a, b = (int(t) for t in text.split(","))
    except ValueError:
        raise SystemExit(f"--refine must be 'auto' or 'R_XY,R_THETA' (e.g. 2,2), got {text!r}")
    return a, b


@with_devices
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--failure", choices=FAILURES, default="obstacle")
    p.add_argument("--grid", type=int, default=None, help="points per axis (nx = ny = nθ); preset default")
    p.add_argument("--horizon", type=float, default=None, help="seconds; omit for the converged value")
    p.add_argument("--tol", type=float, default=1e-6)
    p.add_argument("--refine", default="auto", help="internal refinement 'auto' or 'R_XY,R_THETA'")
    args = p.parse_args(argv)
    preset = select_preset(PRESETS, args.preset)
    n = args.grid if args.grid is not None else preset["grid"]
    if n < 3:
        p.error(f"--grid must be >= 3, got {n}")
    out = ensure_out_dir(args.out, args)
    refine = parse_refine(args.refine)
    bar = tqdm(total=2, desc=f"ground truth {args.failure} {n}^3")
    gt = solve_dubins(args.failure, (n, n, n), horizon=args.horizon, tol=args.tol, refine=refine,
                      warm_timing=True)
    bar.update(1)
    gt.save(out / "groundtruth.npz")
    from experiments._plots_dubins import plot_value_slices
    plot_value_slices(gt, out / "value_slices.png")
    bar.update(1)
    bar.close()
    info = gt.info
    summary = {
        "failure": args.failure, "grid": [n, n, n], "internal_grid": info["internal_grid"],
        "refine": info["refine"], "horizon": args.horizon, "tol": args.tol,
        "iterations": info["iterations"], "last_change": info["last_change"], "converged": info["converged"],
        "solve_seconds": info["warm_solve_seconds"], "compile_and_solve_seconds": info["solve_seconds"],
        "safe_fraction": gt.safe_fraction(), "preset": args.preset, "device": device_info(),
    }
    write_json(out / "groundtruth.json", summary)
    print(f"{args.failure} {n}^3: {info['iterations']} iterations, safe fraction {summary['safe_fraction']:.4f}, "
          f"solve {summary['solve_seconds']:.3f} s (with compilation {summary['compile_and_solve_seconds']:.3f} s) on {jax.default_backend()} -> {out}")
    return summary


if __name__ == "__main__":
    main()
