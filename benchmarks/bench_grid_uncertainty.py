"""The Dubins evaluation's grid pass of the uncertainty: u of every action at every grid latent.

    python -m benchmarks.bench_grid_uncertainty --preset paper --out results/bench_grid_uncertainty

What ``experiments._dubins_loop.evaluate`` runs once per seed and method (its ``u`` part):
``Uncertainty.score_all_actions(feat (B, F), eye(3))`` on the evaluation grid's latents, B = eval_xy² ×
eval_theta (paper: 51² × 8 = 20 808 latents × 3 actions), with the pipeline's Dubins ensemble
(K = 10 members, d_in = feat + 3, d_out = deter, the preset's hidden widths) at random weights: the
time does not depend on the weights. Each row times the first call (compilation included) and the
median of warm calls, for the one-shot call and fixed-size chunks, with the parameters as device
arrays and as numpy arrays (what a stage loaded from disk held), beside the members' forward pass
alone (one shot, when the chunks include it), and records how far each chunk size's scores are from the
method's first row's (chunking can change the last digits: a matmul's blocking depends on its rows).
Writes ``bench_grid_uncertainty.json``.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.io import device_info, device_line, write_json

# world-model preset (feat and deter sizes), uncertainty preset (hidden widths), grid, chunk sizes
PRESETS = {
    "smoke": dict(wm="smoke", uq="smoke", eval_xy=9, eval_theta=2, chunks=(None, 64), reps=2),
    "quick": dict(wm="quick", uq="quick", eval_xy=31, eval_theta=8, chunks=(None, 2048), reps=3),
    "paper": dict(wm="paper", uq="paper", eval_xy=51, eval_theta=8, chunks=(2048, None, 8192), reps=3),
}
METHODS = ("pairwise_cs", "jrd_abs")
NUM_MEMBERS = 10   # the Dubins pipeline's ensemble (uncertainty.api.train_method)


def ensemble_config(preset: dict):
    """The pipeline's Dubins ensemble config for a preset -> (EnsembleConfig, feat dim)."""
    from unisafe_jax.uncertainty.api import uncertainty_preset
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig
    from unisafe_jax.world_model import stoch_dim, world_model_preset

    spec = (("image", (64, 64, 3), "uint8"),)   # the image size does not change feat
    wm = world_model_preset(preset["wm"], spec, 3)
    f_dim = stoch_dim(wm) + wm.deter
    uq = uncertainty_preset(preset["uq"])
    return EnsembleConfig(num_members=NUM_MEMBERS, d_in=f_dim + 3, d_out=wm.deter,
                          hidden_mults=tuple(uq.hidden_mults)), f_dim


def _timed(fn, reps: int) -> tuple[dict, object]:
    """-> (first-call and warm timings, the last call's output)."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t
    warm = []
    for _ in range(reps):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        warm.append(time.perf_counter() - t)
    return {"first_s": first, "warm_median_s": float(np.median(warm)), "warm_min_s": float(np.min(warm))}, out


def bench(preset: dict, key) -> dict:
    """Rows of timings for every method x chunk size (see the module docstring)."""
    from unisafe_jax.uncertainty.api import Uncertainty
    from unisafe_jax.uncertainty.ensemble import ensemble_apply_logvar, init_ensemble

    config, f_dim = ensemble_config(preset)
    params = init_ensemble(config, key)
    b = preset["eval_xy"] ** 2 * preset["eval_theta"]
    feat = jax.random.normal(jax.random.fold_in(key, 1), (b, f_dim))
    actions = np.eye(3, dtype=np.float32)
    rows = []
    if None in preset["chunks"]:   # the members alone, one shot
        x = jnp.concatenate([jnp.repeat(feat, 3, 0), jnp.tile(jnp.asarray(actions), (b, 1))], -1)
        members = jax.jit(lambda p, x: ensemble_apply_logvar(p, config, x))
        rows.append({"part": "members_forward", "latents": b, "queries": 3 * b,
                     **_timed(lambda: members(params, x), preset["reps"])[0]})
        _print(rows[-1])
    host_params = jax.device_get(params)   # numpy leaves, as a loaded stage may hold them
    for method in preset.get("methods", METHODS):
        for where, p in (("device", params), ("host", host_params)):
            u = Uncertainty(method=method, params=p, model_config=config)
            ref = None     # the scores of the method's first row: do other chunk sizes change the digits?
            for chunk in preset["chunks"]:
                r, scores = _timed(lambda: np.asarray(u.score_all_actions(feat, actions, batch=chunk)), preset["reps"])
                ref = (chunk, scores) if ref is None else ref
                rows.append({"part": "score_all_actions", "method": method, "params": where, "batch": chunk,
                             "latents": b, "queries": 3 * b, "queries_per_s_warm": 3 * b / r["warm_median_s"],
                             "reference_batch": ref[0], "max_abs_diff_vs_reference": float(np.abs(scores - ref[1]).max()),
                             "bitwise_equal_to_reference": bool(np.array_equal(scores, ref[1])),
                             "result_devices": sorted(str(d) for d in
                                                      u.score_all_actions(feat[:8], actions).devices()), **r})
                _print(rows[-1])
    return {"ensemble": dataclasses.asdict(config), "feat_dim": f_dim, "rows": rows}


def _print(r: dict) -> None:
    print(f"{r['part']:18s} {r.get('method', ''):12s} {r.get('params', ''):6s} batch {str(r.get('batch', '-')):>5s}: "
          f"first {r['first_s']:7.2f} s, warm {r['warm_median_s'] * 1e3:9.1f} ms"
          + (f" ({r['queries_per_s_warm']:,.0f} q/s; max |diff| vs batch {r['reference_batch']}: "
             f"{r['max_abs_diff_vs_reference']:.2g})" if "queries_per_s_warm" in r else ""), flush=True)


@with_devices
def main(argv=None):
    parser = base_parser(__doc__.splitlines()[0], default_preset="quick")
    parser.add_argument("--chunks", default=None,
                        help="comma-separated latents per call ('none': one shot); default: the preset's")
    parser.add_argument("--methods", default=",".join(METHODS))
    args = parser.parse_args(argv)
    p = dict(select_preset(PRESETS, args.preset))
    if args.chunks:
        try:
            p["chunks"] = tuple(None if c.strip().lower() == "none" else int(c) for c in args.chunks.split(","))
        except ValueError:
            parser.error(f"--chunks {args.chunks!r}: give comma-separated positive ints or 'none'")
        if any(c is not None and c < 1 for c in p["chunks"]):
            parser.error(f"--chunks {args.chunks!r}: chunk sizes must be >= 1")
    from unisafe_jax.uncertainty.interface import ENSEMBLE_METHODS
    bad = [m for m in args.methods.split(",") if m.strip() and m.strip() not in ENSEMBLE_METHODS]
    if bad:
        parser.error(f"--methods: {bad} are not ensemble methods {list(ENSEMBLE_METHODS)}")
    p["methods"] = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    out = ensure_out_dir(args.out, args, on_change="history")
    info = device_info()
    res = {"preset": args.preset, **bench(p, jax.random.PRNGKey(args.seed)), "device": info}
    write_json(out / "bench_grid_uncertainty.json", res)
    print(device_line(info))
    return res


if __name__ == "__main__":
    main()
