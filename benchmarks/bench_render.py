"""Throughput of the ray-cast renderer: camera pairs (front + wrist) per second vs batch size,
resolution and shadows, on a ~25-geom arm + table + three-block scene (render_scenes.arm_like_xml).

    python -m benchmarks.bench_render --preset paper --out runs/bench_render

Poses come from one vmapped ``mjx.forward`` per batch size (random joint angles); the timed
function is ``jit(vmap(render))`` on that batch, so physics is excluded. Writes
``OUT/bench_render.json`` (and sample images ``OUT/bench_render_samples.png``) with one record per configuration (compile seconds, seconds per call,
camera_pairs_per_s = env renders/s, images_per_s = 2x that, XLA temp bytes) and the device.
A configuration that fails (e.g. out of memory) is recorded with its error and the run goes on.
"""

from __future__ import annotations

import dataclasses
import time
import traceback

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.envs.blocks import render as R
from unisafe_jax.envs.blocks.render_scenes import arm_like_xml
from unisafe_jax.io import device_info, write_json


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    batches: tuple
    sizes: tuple
    shadows: tuple = (False, True)
    reps: int = 5
    min_seconds: float = 0.5


PRESETS = {
    "smoke": BenchConfig(batches=(4,), sizes=(16,), reps=1, min_seconds=0.0),
    "quick": BenchConfig(batches=(64, 256), sizes=(64,), reps=2, min_seconds=0.0),
    "paper": BenchConfig(batches=(256, 1024, 4096), sizes=(64, 128), reps=10, min_seconds=1.0),
}


def _poses(mx, nq, batch, seed):
    q = jax.random.uniform(jax.random.PRNGKey(seed), (batch, nq), minval=-1.0, maxval=1.0)
    fwd = jax.jit(jax.vmap(lambda qi: mjx.forward(mx, mjx.make_data(mx).replace(qpos=qi))))
    return jax.block_until_ready(fwd(q))


def bench_one(m, datas, size, shadows, reps, min_seconds, pixel_chunks, geom_loop="reduce"):
    fn = jax.jit(jax.vmap(R.make_renderer(m, ("front", "wrist"), size, shadows=shadows,
                                          pixel_chunks=pixel_chunks, geom_loop=geom_loop)))
    t0 = time.perf_counter()
    compiled = fn.lower(datas).compile()
    compile_s = time.perf_counter() - t0
    temp_bytes = None
    try:
        ma = compiled.memory_analysis()
        temp_bytes = int(ma.temp_size_in_bytes) if ma is not None else None
    except Exception:  # memory analysis is optional per backend
        pass
    out = jax.block_until_ready(compiled(datas))             # warm-up
    calls, t0 = 0, time.perf_counter()
    while calls < reps or time.perf_counter() - t0 < min_seconds:
        out = compiled(datas)
        calls += 1
    jax.block_until_ready(out)
    dt = (time.perf_counter() - t0) / calls
    batch = datas.qpos.shape[0]
    img = np.asarray(out["front"][0])
    return dict(batch=batch, size=size, shadows=shadows, pixel_chunks=pixel_chunks,
                geom_loop=geom_loop, compile_s=compile_s, seconds_per_call=dt, calls=calls,
                camera_pairs_per_s=batch / dt, images_per_s=2 * batch / dt,
                xla_temp_bytes=temp_bytes, mean_pixel_front=float(img.mean()))


@with_devices
def main(argv=None):
    parser = base_parser(__doc__.splitlines()[0], default_preset="quick")
    parser.add_argument("--batches", type=int, nargs="+", help="override the preset's batch sizes")
    parser.add_argument("--sizes", type=int, nargs="+", help="override the preset's resolutions")
    parser.add_argument("--pixel-chunks", type=int, default=1, help="RenderOptions.pixel_chunks")
    parser.add_argument("--geom-loop", nargs="+", default=["reduce"], choices=["reduce", "unroll"],
                        help="RenderOptions.geom_loop variants to time")
    parser.add_argument("--no-shadows", action="store_true", help="only shadows off")
    args = parser.parse_args(argv)
    cfg = select_preset(PRESETS, args.preset)
    batches = tuple(args.batches or cfg.batches)
    sizes = tuple(args.sizes or cfg.sizes)
    shadows = (False,) if args.no_shadows else cfg.shadows
    out_dir = ensure_out_dir(args.out, args, on_change="history")

    m = mujoco.MjModel.from_xml_string(arm_like_xml())
    mx = mjx.put_model(m)
    n_drawn = len(R.scene_tables(m).geom_ids)
    results = []
    record = dict(benchmark="bench_render", preset=args.preset, device=device_info(),
                  scene=dict(name="arm_like", ngeom=m.ngeom, drawn_geoms=n_drawn, cameras=2),
                  results=results)
    for batch in batches:
        datas = _poses(mx, m.nq, batch, args.seed)
        for size in sizes:
            for sh, loop in ((sh, loop) for sh in shadows for loop in args.geom_loop):
                chunks = args.pixel_chunks if (size * size) % args.pixel_chunks == 0 else 1
                try:
                    r = bench_one(m, datas, size, sh, cfg.reps, cfg.min_seconds, chunks, loop)
                except Exception as e:  # record failures (OOM) and continue
                    r = dict(batch=batch, size=size, shadows=sh, pixel_chunks=chunks, geom_loop=loop,
                             error=f"{type(e).__name__}: {e}"[:2000],
                             traceback=traceback.format_exc()[-2000:])
                results.append(r)
                msg = (f"batch {batch:5d} size {size:3d} shadows {sh!s:5} {loop:6}: "
                       + (f"{r['camera_pairs_per_s']:10.0f} camera-pairs/s "
                          f"({r['seconds_per_call'] * 1e3:.2f} ms/call, compile {r['compile_s']:.1f} s)"
                          if "error" not in r else f"FAILED {r['error'][:200]}"))
                print(msg, flush=True)
                write_json(out_dir / "bench_render.json", record)
        del datas
    write_json(out_dir / "bench_render.json", record)
    _save_samples(m, out_dir, max(sizes))
    return record


def _save_samples(m, out_dir, size):
    """PNG of both cameras (shadows off / on) for a few random poses, to eyeball the renderer."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no sample PNG")
        return
    datas = _poses(mjx.put_model(m), m.nq, 3, 1)
    fig, axes = plt.subplots(3, 4, figsize=(8, 6))
    for col, sh in enumerate((False, True)):
        out = jax.jit(jax.vmap(R.make_renderer(m, ("front", "wrist"), size, shadows=sh)))(datas)
        for row in range(3):
            for c, cam in enumerate(("front", "wrist")):
                ax = axes[row, 2 * col + c]
                ax.imshow(np.asarray(out[cam][row]), interpolation="nearest")
                ax.set_title(f"{cam} shadows={sh}", fontsize=7)
                ax.axis("off")
    fig.tight_layout()
    fig.savefig(out_dir / "bench_render_samples.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
