"""Batched RGB camera rendering of an MJX scene by analytic ray casting in JAX.

``make_renderer(mj_model, camera_names, size, **options)`` returns a pure function
``render(data: mjx.Data) -> {camera_name: uint8 (size, size, 3)}`` that can be jitted and
vmapped over a batch of ``mjx.Data`` (so it can run inside a jitted, vmapped env step).

What it draws: the model's primitive geoms (plane, sphere, capsule, ellipsoid, cylinder, box;
meshes as their bounding box by default) with their ``rgba`` colour (or the material's colour
when the geom keeps MuJoCo's default rgba), lit by one fixed directional light with ambient and
Lambertian diffuse terms, optional hard shadows, on a flat background colour. Textures,
transparency (alpha in (0, 1) is drawn opaque), specular light and anti-aliasing are left out.
Geoms with alpha 0, or outside ``geom_groups`` (MuJoCo's viewer default: groups 0, 1, 2), are
not drawn. Per-step inputs are only ``data.geom_xpos/geom_xmat`` and ``data.cam_xpos/cam_xmat``;
everything static (types, sizes, colours, visible set, per-pixel camera rays) is taken once on
the host from ``mj_model``.

Camera convention (MuJoCo's): the camera looks along -z of its frame, +y is up, +x right;
``cam_fovy`` is the vertical field of view in degrees. Row 0 of the image is the top row (the
orientation of ``mujoco.Renderer``). Pixel (i, j) samples its centre.

Speed design. One env, one camera, P pixels, G geoms means P*G ray-geom tests. Geoms are grouped
by type on the host so each test runs only its own type's formula; every test is written as
component-wise float32 arithmetic on arrays laid out (geom, camera, pixel) (no small matmuls, no
python loops over pixels), so XLA fuses a whole group into one reduction whose inner loop runs
over geoms. The nearest hit is found with a single min-reduction over an int32 key that packs the
float32 hit distance (positive floats order like their bit patterns) with the geom index in the
low mantissa bits, which avoids a separate argmin pass. Normals and colours are then computed
only for the one geom hit per pixel. Spheres skip the change of frame; capsules and cylinders
test only the cap on the side where the ray enters their infinite cylinder (one quadratic less).
The ray-primitive formulas live in ``render_primitives.py``. Shadows (``shadows=True``) cast a
second ray per pixel toward the light through the same any-hit machinery (planes never block
the light); on the CPU that cost x1.8 (same run, 25 geoms, 64x64). ``pixel_chunks > 1``
processes the pixels in sequential chunks (``lax.map``), bounding temporary memory if XLA does
not fuse a group on some backend; ``geom_loop="unroll"`` is an alternative program layout (on
the CPU 2.6-3.7x slower and slower to compile; on the GPU the one that compiles quickly: the
block env's cameras compiled in 35 s with it on an H200, while one "reduce" fusion took 2 min 25 s
on an H100, so the env picks per backend). Culling by bounding spheres is left out: in this
dense SIMD layout a culled test costs as much as a real one. bfloat16 is not used: its 8-bit
mantissa resolves depth to ~0.4%, i.e. ~4 mm at 1 m, which makes touching blocks z-fight.

Alternative considered: MuJoCo Warp's batch renderer (used by MuJoCo Playground) ray-casts the
scene with a BVH in hand-written Warp CUDA kernels; it scales better with geom count and draws
meshes (and, in recent versions, textures). It needs ``warp`` + ``mujoco_warp`` (not installed
here), runs only on NVIDIA GPUs, and (as far as we know, unverified here) reads the Warp
backend's data, so the env's physics would have to move to MJX's Warp backend too. Ray casting in plain JAX trades the mesh/texture looks and
the BVH's scaling with geom count for portability (the same code runs on the CPU for tests and
on the GPU), fusion into the one jitted, vmapped env step, jit/vmap transparency (pure function
of ``mjx.Data``), exact agreement with ``mj_ray``, and no extra dependency. With ~30 primitive
geoms, brute force over geoms is cheap; with hundreds of geoms or meshes, Warp would win.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Dict, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from unisafe_jax.envs.blocks.render_primitives import (BOX, CAPSULE, CYLINDER, ELLIPSOID, HIT as _HIT,
                                                         MESH, PLANE, SPHERE, EPS as _EPS)

_T = mujoco.mjtGeom
_TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", ELLIPSOID: "ellipsoid",
               CYLINDER: "cylinder", BOX: "box"}
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """Options of :func:`make_renderer` (all static).

    light_dir: world-frame direction *toward* the light (normalised internally).
    ambient, diffuse: shading = rgb * (ambient + diffuse * max(n . light, 0) * lit).
    background: RGB in [0, 1] where a ray hits nothing.
    shadows: cast a hard-shadow ray toward the light from every hit point.
    geom_groups: geom groups that are drawn (MuJoCo's viewer default is 0, 1, 2).
    mesh: how mesh geoms are drawn: "box" (their local bounding box), "skip" or "error".
    pixel_chunks: split the pixels into this many sequential chunks (must divide size*size).
    geom_loop: "reduce": per geom type one (geom, camera, pixel) array min-reduced over geoms;
        "unroll": one elementwise min chain over the geoms (a single loop fusion over pixels,
        never a (geom, pixel) temporary; larger program). Same images; pick the faster per backend.
    """

    light_dir: tuple = (0.4, 0.25, 1.0)
    ambient: float = 0.35
    diffuse: float = 0.65
    background: tuple = (0.45, 0.55, 0.7)
    shadows: bool = False
    geom_groups: tuple = (0, 1, 2)
    mesh: str = "box"
    pixel_chunks: int = 1
    geom_loop: str = "reduce"

    def __post_init__(self):
        if self.geom_loop not in ("reduce", "unroll"):
            raise ValueError(f"geom_loop must be 'reduce' or 'unroll', got {self.geom_loop!r}")
        if self.mesh not in ("box", "skip", "error"):
            raise ValueError(f"mesh must be 'box', 'skip' or 'error', got {self.mesh!r}")
        if len(self.light_dir) != 3 or not np.all(np.isfinite(self.light_dir)) or \
                np.linalg.norm(self.light_dir) == 0:
            raise ValueError(f"light_dir must be a finite non-zero 3-vector, got {self.light_dir}")
        if len(self.background) != 3:
            raise ValueError(f"background must be RGB (3 values), got {self.background}")
        if int(self.pixel_chunks) < 1:
            raise ValueError(f"pixel_chunks must be >= 1, got {self.pixel_chunks}")


@dataclasses.dataclass(frozen=True)
class SceneTables:
    """Static per-geom data of the drawn geoms (numpy, host side).

    geom_ids (V,) model geom indices that are drawn; type (V,) mjtGeom (meshes mapped to BOX);
    size (V, 3); offset (V, 3) box centre in the geom frame (mesh bounding boxes); rgb (V, 3).
    """

    geom_ids: np.ndarray
    type: np.ndarray
    size: np.ndarray
    offset: np.ndarray
    rgb: np.ndarray


def scene_tables(mj_model: mujoco.MjModel, options: RenderOptions = RenderOptions()) -> SceneTables:
    """Select the drawn geoms of ``mj_model`` and collect their static data."""
    ids, types, sizes, offsets, rgbs = [], [], [], [], []
    groups = set(int(g) for g in options.geom_groups)
    for g in range(mj_model.ngeom):
        rgba = np.asarray(mj_model.geom_rgba[g], dtype=np.float32)
        matid = int(mj_model.geom_matid[g])
        if matid >= 0 and np.allclose(rgba, _DEFAULT_RGBA):
            rgba = np.asarray(mj_model.mat_rgba[matid], dtype=np.float32)
        if rgba[3] <= 0 or int(mj_model.geom_group[g]) not in groups:
            continue
        t = int(mj_model.geom_type[g])
        size = np.asarray(mj_model.geom_size[g], dtype=np.float32)
        offset = np.zeros(3, np.float32)
        if t == MESH:
            if options.mesh == "skip":
                continue
            if options.mesh == "error":
                raise ValueError(f"geom {g} ({mujoco.mj_id2name(mj_model, _T.mjOBJ_GEOM, g)}) is a "
                                 "mesh; the ray caster draws meshes only with mesh='box' or skips them")
            aabb = np.asarray(mj_model.geom_aabb[g], dtype=np.float32)
            t, offset, size = BOX, aabb[:3], aabb[3:]
        elif t not in _TYPE_NAMES:
            raise ValueError(f"geom {g} has type {t} ({_T(t).name}), which the ray caster cannot draw; "
                             "put it in a group outside geom_groups or give it alpha 0")
        ids.append(g)
        types.append(t)
        sizes.append(size)
        offsets.append(offset)
        rgbs.append(rgba[:3])
    if not ids:
        raise ValueError("no drawable geoms (check geom_groups and rgba alpha)")
    if len(ids) >= 1 << 12:
        raise ValueError(f"{len(ids)} drawable geoms; at most {(1 << 12) - 1} are supported")
    return SceneTables(np.array(ids, np.int32), np.array(types, np.int32),
                       np.stack(sizes).astype(np.float32), np.stack(offsets).astype(np.float32),
                       np.stack(rgbs).astype(np.float32))


def camera_rays(fovy_deg: float, size: int) -> np.ndarray:
    """Unit ray directions (size*size, 3) in the camera frame, row-major from the top-left pixel."""
    tan_half = math.tan(math.radians(fovy_deg) / 2.0)
    c = (np.arange(size, dtype=np.float64) + 0.5) / size * 2.0 - 1.0   # -1..1 across the image
    u = np.broadcast_to(c[None, :], (size, size)) * tan_half           # x right
    v = np.broadcast_to(-c[:, None], (size, size)) * tan_half          # y up, row 0 at the top
    d = np.stack([u, v, -np.ones_like(u)], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)



def _to_local(vec, mat):
    """R^T v for v given as 3 component arrays and R (..., 3, 3) split into broadcastable entries."""
    return tuple(vec[0] * mat[0][k] + vec[1] * mat[1][k] + vec[2] * mat[2][k] for k in range(3))


def _nearest_hits(groups, gpos, gmat, gsize, origin, direction, index_bits):
    """Packed nearest-hit key (C, P) int32 over all geom groups.

    groups: list of (type, local index array (Gt,), offset (Gt, 3)).
    gpos (V, 3), gmat (V, 3, 3), gsize (V, 3) drawn-geom poses and sizes; origin: 3 arrays
    broadcastable to (C, P); direction: 3 arrays (C, P). Per group arrays are (Gt, C, P).
    """
    low = (1 << index_bits) - 1
    key = None
    for gtype, idx, offset in groups:
        size = gsize[idx]
        pos = gpos[idx][:, None, None, :]                      # (Gt, 1, 1, 3)
        mat = gmat[idx][:, None, None, :, :]                   # (Gt, 1, 1, 3, 3)
        m = [[mat[..., i, k] for k in range(3)] for i in range(3)]
        rel = tuple(origin[k][None] - pos[..., k] for k in range(3))
        if gtype == SPHERE:          # rotation invariant: skip the change of frame
            o, d = rel, tuple(direction[k][None] for k in range(3))
        else:
            o = _to_local(rel, m)
            o = tuple(o[k] - offset[:, k][:, None, None] for k in range(3))
            d = _to_local(tuple(direction[k][None] for k in range(3)), m)
        s = tuple(size[:, k][:, None, None] for k in range(3))
        t = _HIT[gtype](o, d, s)
        bits = jax.lax.bitcast_convert_type(t.astype(jnp.float32), jnp.int32) & 0x7FFFFFFF  # -0 -> 0
        gid = jnp.asarray(idx, jnp.int32)[:, None, None]
        k = jnp.min((bits & ~low) | gid, axis=0)
        key = k if key is None else jnp.minimum(key, k)
    return key


def _any_hit(groups, gpos, gmat, gsize, origin, direction):
    """Whether each ray (origin (C, P) arrays, direction broadcastable) hits any drawn geom."""
    hit = None
    for gtype, idx, offset in groups:
        size = gsize[idx]
        if gtype == PLANE:           # a one-sided plane below the scene never blocks the light
            continue
        pos = gpos[idx][:, None, None, :]
        mat = gmat[idx][:, None, None, :, :]
        m = [[mat[..., i, k] for k in range(3)] for i in range(3)]
        rel = tuple(origin[k][None] - pos[..., k] for k in range(3))
        if gtype == SPHERE:
            o, d = rel, tuple(jnp.asarray(direction[k])[None] for k in range(3))
        else:
            o = _to_local(rel, m)
            o = tuple(o[k] - offset[:, k][:, None, None] for k in range(3))
            d = _to_local(tuple(jnp.asarray(direction[k])[None] for k in range(3)), m)
        s = tuple(size[:, k][:, None, None] for k in range(3))
        h = jnp.any(_HIT[gtype](o, d, s) < jnp.inf, axis=0)
        hit = h if hit is None else hit | h
    return hit


def _normals(tables_j, gid, gpos, gmat, gsize, point):
    """World-frame unit normals (C, P, 3) at ``point`` (C, P, 3) on drawn geom ``gid`` (C, P)."""
    gtype = tables_j["type"][gid]
    size = gsize[gid]
    R = gmat[gid]                                              # (C, P, 3, 3)
    p = jnp.einsum("cpji,cpj->cpi", R, point - gpos[gid]) - tables_j["offset"][gid]
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    sx, sy, sz = size[..., 0], size[..., 1], size[..., 2]
    zero, one = jnp.zeros_like(px), jnp.ones_like(px)
    h_clip = jnp.clip(pz, -sy, sy)
    cyl_cap = jnp.abs(jnp.abs(pz) - sy) < jnp.abs(jnp.sqrt(px * px + py * py) - sx)
    ax = jnp.abs(p) / jnp.maximum(size, _EPS)
    box_axis = jnp.argmax(ax, axis=-1)
    box_n = jax.nn.one_hot(box_axis, 3, dtype=p.dtype) * jnp.sign(p)
    cases = {
        PLANE: jnp.stack([zero, zero, one], -1),
        SPHERE: p,
        ELLIPSOID: p / jnp.maximum(size * size, _EPS),
        CAPSULE: jnp.stack([px, py, pz - h_clip], -1),
        CYLINDER: jnp.where(cyl_cap[..., None], jnp.stack([zero, zero, jnp.sign(pz)], -1),
                            jnp.stack([px, py, zero], -1)),
        BOX: box_n,
    }
    present = tables_j["present_types"]
    n = cases[present[0]]
    for t in present[1:]:
        n = jnp.where((gtype == t)[..., None], cases[t], n)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), _EPS)
    return jnp.einsum("cpij,cpj->cpi", R, n)


def _setup(mj_model, camera_names, size, options):
    """Host-side preparation shared by :func:`make_renderer` and :func:`make_raycaster`."""
    unknown = sorted(set(options) - {f.name for f in dataclasses.fields(RenderOptions)})
    if unknown:
        raise ValueError(f"unknown render option(s) {unknown}; valid: "
                         f"{[f.name for f in dataclasses.fields(RenderOptions)]}")
    opts = RenderOptions(**options)
    if isinstance(camera_names, str):
        camera_names = [camera_names]
    if not camera_names:
        raise ValueError("camera_names is empty")
    if isinstance(size, bool) or int(size) != size or size < 1:
        raise ValueError(f"size must be a positive int, got {size!r}")
    size = int(size)
    npix = size * size
    if npix % opts.pixel_chunks:
        raise ValueError(f"pixel_chunks={opts.pixel_chunks} must divide size*size={npix}")
    cam_ids = []
    for name in camera_names:
        cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i)
                     for i in range(mj_model.ncam)]
            raise ValueError(f"camera {name!r} not in the model; it has {names}")
        if int(mj_model.cam_projection[cid]) != 0:
            raise ValueError(f"camera {name!r} is orthographic; only perspective cameras are supported")
        if np.any(np.asarray(mj_model.cam_sensorsize[cid]) > 0):
            raise ValueError(f"camera {name!r} uses sensorsize/intrinsics; only fovy cameras are supported")
        cam_ids.append(cid)
    tables = scene_tables(mj_model, opts)
    groups = []
    for t in sorted(set(tables.type.tolist())):
        idx = np.nonzero(tables.type == t)[0].astype(np.int32)
        if opts.geom_loop == "unroll":
            groups.extend((t, idx[i:i + 1], tables.offset[idx[i:i + 1]]) for i in range(len(idx)))
        else:
            groups.append((t, idx, tables.offset[idx]))
    rays = np.stack([camera_rays(float(mj_model.cam_fovy[c]), size) for c in cam_ids])  # (C, P, 3)
    return opts, tuple(camera_names), size, np.array(cam_ids, np.int32), rays, tables, groups


def _build(mj_model, camera_names, size, options, mode):
    opts, names, size, cam_ids_np, rays, tables, groups = _setup(mj_model, camera_names, size, options)
    npix = size * size
    index_bits = max(1, int(np.ceil(np.log2(len(tables.geom_ids) + 1))))
    low = (1 << index_bits) - 1
    tables_j = {"type": jnp.asarray(tables.type), "size": jnp.asarray(tables.size),
                "offset": jnp.asarray(tables.offset), "rgb": jnp.asarray(tables.rgb),
                "present_types": sorted(set(tables.type.tolist()))}
    model_ids = jnp.asarray(tables.geom_ids)
    light = np.asarray(opts.light_dir, np.float64)
    light = (light / np.linalg.norm(light)).astype(np.float32)
    background = jnp.asarray(opts.background, jnp.float32)

    sized_by_model = jnp.asarray(np.asarray(mj_model.geom_type)[tables.geom_ids] != MESH)   # meshes: AABB boxes

    def chunk(cam_pos, cam_mat, gpos, gmat, gsize, ray_chunk):
        # ray_chunk (C, p, 3) camera-frame directions -> world (C, p, 3)
        dirs = jnp.einsum("cij,cpj->cpi", cam_mat, ray_chunk)
        direction = tuple(dirs[..., k] for k in range(3))
        origin = tuple(cam_pos[:, k][:, None] for k in range(3))
        key = _nearest_hits(groups, gpos, gmat, gsize, origin, direction, index_bits)
        gid = key & low
        t = jax.lax.bitcast_convert_type(key & ~low, jnp.float32)
        hit = t < jnp.inf
        gid = jnp.where(hit, gid, 0)
        if mode == "cast":
            return jnp.where(hit, model_ids[gid], -1), jnp.where(hit, t, jnp.inf)
        t = jnp.where(hit, t, 0.0)
        point = cam_pos[:, None, :] + t[..., None] * dirs
        n = _normals(tables_j, gid, gpos, gmat, gsize, point)
        n = jnp.where((jnp.sum(n * dirs, -1) > 0)[..., None], -n, n)   # face the camera
        ndl = jnp.maximum(n @ jnp.asarray(light), 0.0)
        if opts.shadows:
            start = point + 1e-4 * n
            blocked = _any_hit(groups, gpos, gmat, gsize, tuple(start[..., k] for k in range(3)),
                               tuple(jnp.float32(light[k]) for k in range(3)))
            ndl = jnp.where(blocked, 0.0, ndl)
        shade = opts.ambient + opts.diffuse * ndl
        rgb = jnp.clip(tables_j["rgb"][gid] * shade[..., None], 0.0, 1.0)
        rgb = jnp.where(hit[..., None], rgb, background)
        return (jnp.round(rgb * 255.0).astype(jnp.uint8),)       # (C, p, 3)

    def run(data, geom_size=None):
        for field, shape in (("geom_xpos", (mj_model.ngeom, 3)), ("geom_xmat", (mj_model.ngeom, 3, 3)),
                             ("cam_xpos", (mj_model.ncam, 3)), ("cam_xmat", (mj_model.ncam, 3, 3))):
            got = tuple(getattr(data, field).shape)
            if got != shape:
                raise ValueError(f"data.{field} has shape {got}, expected {shape} for this model "
                                 "(vmap the renderer over batched data)")
        gpos = jnp.asarray(data.geom_xpos, jnp.float32)[tables.geom_ids]
        gmat = jnp.asarray(data.geom_xmat, jnp.float32)[tables.geom_ids]
        cam_pos = jnp.asarray(data.cam_xpos, jnp.float32)[cam_ids_np]
        cam_mat = jnp.asarray(data.cam_xmat, jnp.float32)[cam_ids_np]
        if geom_size is None:
            gsize = tables_j["size"]
        else:   # per-episode primitive sizes (e.g. randomised blocks); meshes keep their boxes
            if tuple(geom_size.shape) != (mj_model.ngeom, 3):
                raise ValueError(f"geom_size has shape {tuple(geom_size.shape)}, expected "
                                 f"{(mj_model.ngeom, 3)} (the model's geom_size)")
            gsize = jnp.where(sized_by_model[:, None], jnp.asarray(geom_size, jnp.float32)[tables.geom_ids],
                              tables_j["size"])
        if opts.pixel_chunks == 1:
            outs = chunk(cam_pos, cam_mat, gpos, gmat, gsize, jnp.asarray(rays))
        else:
            k = opts.pixel_chunks
            chunks = jnp.asarray(rays.reshape(len(names), k, npix // k, 3).transpose(1, 0, 2, 3))
            outs = jax.lax.map(lambda r: chunk(cam_pos, cam_mat, gpos, gmat, gsize, r), chunks)
            outs = tuple(jnp.moveaxis(o, 0, 1).reshape((len(names), npix) + o.shape[3:]) for o in outs)
        outs = tuple(o.reshape((len(names), size, size) + o.shape[2:]) for o in outs)
        return {name: tuple(o[i] for o in outs) for i, name in enumerate(names)}

    return run


def make_renderer(mj_model: mujoco.MjModel, camera_names: Sequence[str], size: int,
                  **options) -> Callable[[object], Dict[str, jax.Array]]:
    """Build ``render(data, geom_size=None) -> {name: uint8 (size, size, 3)}`` for the named cameras.

    ``data`` is an ``mjx.Data`` (or anything with ``geom_xpos`` (ngeom, 3), ``geom_xmat``
    (ngeom, 3, 3), ``cam_xpos`` (ncam, 3), ``cam_xmat`` (ncam, 3, 3)) whose poses are current
    (after ``mjx.forward`` / ``mjx.step``). ``options`` are the fields of :class:`RenderOptions`.
    ``geom_size`` (ngeom, 3), optional: the sizes of this episode's model (``mjx.Model.geom_size``
    when sizes are randomised per environment); default: the sizes of ``mj_model``.
    The function is pure; jit and vmap it freely (vmapped data gives (B, size, size, 3) images).
    """
    run = _build(mj_model, camera_names, size, options, "rgb")

    def render(data, geom_size=None) -> Dict[str, jax.Array]:
        return {name: out[0] for name, out in run(data, geom_size).items()}

    return render


def make_raycaster(mj_model: mujoco.MjModel, camera_names: Sequence[str], size: int,
                   **options) -> Callable[[object], Dict[str, tuple]]:
    """Build ``cast(data, geom_size=None) -> {name: (geom_id int32 (size, size), depth float32 (size, size))}``.

    geom_id is the MuJoCo geom index hit by each pixel's ray (-1: none); depth is the distance
    along the unit ray from the camera (inf: none). Same rays, geoms and options as
    :func:`make_renderer` (shading options are ignored); useful for depth images and checks.
    """
    return _build(mj_model, camera_names, size, options, "cast")
