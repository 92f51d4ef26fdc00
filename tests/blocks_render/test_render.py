"""Ray-cast renderer: shapes, determinism, scene dependence, and agreement with MuJoCo's own ray
casting (mjv_select = MuJoCo's camera model + mj_ray; mj_ray along the renderer's rays), a closed-form
sphere footprint, shadows vs mj_ray shadow rays, and vmap == one-by-one."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from mujoco import mjx

from unisafe_jax.envs.blocks import render as R
from unisafe_jax.envs.blocks.render_scenes import arm_like_xml, primitives_xml

CAMS = ("front", "wrist")
N = 16
QPOS = [np.array([0.0, 0.0, 0.0]), np.array([0.25, -0.1, 0.7]), np.array([-0.3, 0.2, -1.2])]


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(primitives_xml())
    mx = mjx.put_model(m)
    fwd = jax.jit(lambda q: mjx.forward(mx, mjx.make_data(mx).replace(qpos=q)))
    render = jax.jit(R.make_renderer(m, CAMS, N))
    cast = jax.jit(R.make_raycaster(m, CAMS, N))
    return dict(m=m, mx=mx, fwd=fwd, render=render, cast=cast)


class _Poses(NamedTuple):
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    cam_xpos: np.ndarray
    cam_xmat: np.ndarray


def _mj_data(m, qpos):
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    return d


def _geomgroup():
    return np.array([1, 1, 1, 0, 0, 0], np.uint8)   # the renderer's default geom_groups


def _mjv_select_ids(m, d, cam_id, n):
    """Per-pixel geom id via MuJoCo's own viewer selection (its camera frustum + mj_ray)."""
    opt = mujoco.MjvOption()
    scn = mujoco.MjvScene(m, 1000)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = cam_id
    mujoco.mjv_updateScene(m, d, opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
    sel, gid = np.zeros(3), np.zeros(1, np.int32)
    fl, sk = np.zeros(1, np.int32), np.zeros(1, np.int32)
    ids = np.empty((n, n), np.int32)
    for i in range(n):
        for j in range(n):
            mujoco.mjv_select(m, d, opt, 1.0, (j + 0.5) / n, 1.0 - (i + 0.5) / n, scn, sel, gid, fl, sk)
            ids[i, j] = gid[0]
    return ids


def _mj_ray_cast(m, d, cam_id, n):
    """Per-pixel (geom id, distance, normal) from mj_ray along unit rays built here from fovy."""
    th = math.tan(math.radians(m.cam_fovy[cam_id]) / 2)
    R_c = d.cam_xmat[cam_id].reshape(3, 3)
    ids = np.empty((n, n), np.int32)
    dist = np.empty((n, n))
    normal = np.zeros((n, n, 3))
    gid, nrm = np.zeros(1, np.int32), np.zeros(3)
    for i in range(n):
        for j in range(n):
            x = ((j + 0.5) / n * 2 - 1) * th
            y = (1 - (i + 0.5) / n * 2) * th
            v = R_c @ np.array([x, y, -1.0])
            v /= np.linalg.norm(v)
            dist[i, j] = mujoco.mj_ray(m, d, d.cam_xpos[cam_id], v, _geomgroup(), 1, -1, gid, nrm)
            ids[i, j] = gid[0]
            normal[i, j] = nrm
    return ids, dist, normal


def test_shapes_dtype_and_errors(scene):
    d = scene["fwd"](jnp.asarray(QPOS[1]))
    out = scene["render"](d)
    assert set(out) == set(CAMS)
    for img in out.values():
        assert img.shape == (N, N, 3) and img.dtype == jnp.uint8
    ids = scene["cast"](d)
    assert ids["front"][0].dtype == jnp.int32 and ids["front"][1].shape == (N, N)
    m = scene["m"]
    with pytest.raises(ValueError, match="not in the model"):
        R.make_renderer(m, ["nope"], N)
    with pytest.raises(ValueError, match="unknown render option"):
        R.make_renderer(m, CAMS, N, shadow=True)
    with pytest.raises(ValueError, match="pixel_chunks"):
        R.make_renderer(m, CAMS, N, pixel_chunks=3)
    with pytest.raises(ValueError, match="geom_xpos"):
        R.make_renderer(m, CAMS, N)(d.replace(geom_xpos=d.geom_xpos[:2]))


def test_deterministic_and_variants_equal(scene):
    d = scene["fwd"](jnp.asarray(QPOS[2]))
    a = scene["render"](d)
    b = scene["render"](d)
    c = jax.jit(R.make_renderer(scene["m"], CAMS, N, pixel_chunks=4))(d)
    u = jax.jit(R.make_renderer(scene["m"], CAMS, N, geom_loop="unroll"))(d)
    for k in CAMS:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(c[k]))
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(u[k]))


@pytest.mark.parametrize("qi", range(len(QPOS)))
def test_geom_ids_match_mujoco(scene, qi):
    """Geom hit per pixel vs mjv_select (MuJoCo's camera model) and vs mj_ray along the same
    rays (distance too); RGB is background exactly where nothing is hit, else the geom's colour."""
    m = scene["m"]
    d = _mj_data(m, QPOS[qi])
    dj = scene["fwd"](jnp.asarray(QPOS[qi]))
    cast, rgb = scene["cast"](dj), scene["render"](dj)
    tables = R.scene_tables(m)
    colour = {int(g): tables.rgb[i] for i, g in enumerate(tables.geom_ids)}
    opts = R.RenderOptions()
    for name in CAMS:
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
        ids, depth = (np.asarray(x) for x in cast[name])
        sel = _mjv_select_ids(m, d, cid, N)
        ref_ids, ref_dist, _ = _mj_ray_cast(m, d, cid, N)
        assert np.mean(ids == sel) >= 0.98, (name, np.mean(ids == sel))
        assert np.mean(ids == ref_ids) >= 0.98, (name, np.mean(ids == ref_ids))
        both = (ids == ref_ids) & (ids >= 0)
        np.testing.assert_allclose(depth[both], ref_dist[both], rtol=1e-4, atol=1e-4)
        assert len(set(ids[ids >= 0].tolist())) >= 2, "scene too empty to test"
        img = np.asarray(rgb[name]).astype(np.float64) / 255
        bg = np.asarray(opts.background)
        np.testing.assert_allclose(img[ids < 0], np.broadcast_to(bg, img[ids < 0].shape), atol=1 / 255)
        for (i, j) in zip(*np.nonzero(ids >= 0)):
            c = colour[int(ids[i, j])]
            shade = img[i, j] / np.maximum(c, 1e-6)           # one scalar in [ambient, ambient+diffuse]
            big = c > 0.3
            assert np.ptp(shade[big]) < 0.05, (name, i, j, img[i, j], c)
            assert opts.ambient - 0.02 <= shade[big].mean() <= opts.ambient + opts.diffuse + 0.02


def test_arm_scene_geom_ids_match_mj_ray():
    """The ~25-geom arm/table/tower benchmark scene (capsule chain, boxes, cylinders) at random
    joint angles, vmapped over a batch: per-pixel geom id vs mj_ray and mjv_select."""
    m = mujoco.MjModel.from_xml_string(arm_like_xml())
    qs = np.random.default_rng(0).uniform(-1, 1, (2, m.nq))
    ds = [_mj_data(m, q) for q in qs]                          # poses from MuJoCo's C forward
    poses = _Poses(*(np.stack([getattr(d, f).reshape(getattr(d, f).shape[0], 3, -1).squeeze(-1)
                               if f.endswith("pos") else getattr(d, f).reshape(-1, 3, 3) for d in ds])
                     .astype(np.float32) for f in _Poses._fields))
    out = jax.jit(jax.vmap(R.make_raycaster(m, CAMS, N)))(poses)
    for b, d in enumerate(ds):
        for name in CAMS:
            cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
            ids = np.asarray(out[name][0][b])
            ref, _, _ = _mj_ray_cast(m, d, cid, N)
            assert np.mean(ids == ref) >= 0.98, (name, b, np.mean(ids == ref))
            assert np.mean(ids == _mjv_select_ids(m, d, cid, N)) >= 0.98
            assert len(set(ids[ids >= 0].tolist())) >= 3


CLOSEUP = {"sphere": "0.2", "capsule": "0.12 0.15", "ellipsoid": "0.25 0.12 0.18",
           "cylinder": "0.15 0.12", "box": "0.2 0.1 0.15", "plane": "0.25 0.15 0.1"}


@pytest.mark.parametrize("gtype", sorted(CLOSEUP))
def test_closeup_primitive_matches_mj_ray(gtype):
    """One primitive filling the view from its z axis and from random directions and orientations
    (poses written straight into the data): hit/miss per pixel vs mj_ray >= 98%, depths equal
    where both hit."""
    n = 16
    m = mujoco.MjModel.from_xml_string(f"""<mujoco><worldbody>
      <camera name="cam" fovy="60"/><geom type="{gtype}" size="{CLOSEUP[gtype]}"/>
    </worldbody></mujoco>""")
    cast = jax.jit(R.make_raycaster(m, ["cam"], n))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    th = math.tan(math.radians(30))
    for k in range(5):
        quat = rng.normal(size=4)
        mujoco.mju_normalize4(quat)
        gmat = np.zeros(9)
        mujoco.mju_quat2Mat(gmat, quat)
        gpos = rng.uniform(-0.05, 0.05, 3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        if k == 0:                               # look straight down the geom's z axis
            u = gmat.reshape(3, 3)[:, 2].copy()
        elif gtype == "plane":                   # one-sided: view the front face
            u = gmat.reshape(3, 3)[:, 2] + 0.6 * u
            u /= np.linalg.norm(u)
        x = np.cross([0.3, 0.5, 0.8], u)
        x /= np.linalg.norm(x)
        cmat = np.stack([x, np.cross(u, x), u], axis=1)        # columns: camera axes in world
        cpos = gpos + rng.uniform(0.4, 0.7) * u
        d.geom_xpos[0], d.geom_xmat[0], d.cam_xpos[0], d.cam_xmat[0] = gpos, gmat, cpos, cmat.ravel()
        poses = _Poses(*(np.asarray(a, np.float32)[None] for a in
                         (gpos, gmat.reshape(3, 3), cpos, cmat)))
        ids, depth = (np.asarray(a) for a in cast(poses)["cam"])
        ref = np.empty((n, n), np.int32)
        ref_d = np.empty((n, n))
        gid = np.zeros(1, np.int32)
        for i in range(n):
            for j in range(n):
                v = cmat @ np.array([((j + 0.5) / n * 2 - 1) * th, (1 - (i + 0.5) / n * 2) * th, -1.0])
                ref_d[i, j] = mujoco.mj_ray(m, d, cpos, v / np.linalg.norm(v), None, 1, -1, gid)
                ref[i, j] = gid[0]
        assert 0.05 < np.mean(ref == 0) < 1.0, "geom should fill part of the view"
        assert np.mean(ids == ref) >= 0.98, (gtype, np.mean(ids == ref))
        both = (ids == 0) & (ref == 0)
        np.testing.assert_allclose(depth[both], ref_d[both], rtol=1e-4, atol=1e-5)


def test_moving_geom_changes_the_right_pixels(scene):
    """Moving the hand changes front-camera pixels exactly where mj_ray sees the hand (before or
    after), nowhere else; the wrist camera (on the hand) sees a different view."""
    m = scene["m"]
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "hand")
    q0, q1 = QPOS[0], np.array([0.1, 0.15, 0.4])
    r0 = scene["render"](scene["fwd"](jnp.asarray(q0)))
    r1 = scene["render"](scene["fwd"](jnp.asarray(q1)))
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "front")
    ids0, _, _ = _mj_ray_cast(m, _mj_data(m, q0), cid, N)
    ids1, _, _ = _mj_ray_cast(m, _mj_data(m, q1), cid, N)
    changed = np.any(np.asarray(r0["front"]) != np.asarray(r1["front"]), axis=-1)
    expected = (ids0 == hand) | (ids1 == hand)
    assert changed.sum() > 0 and expected.sum() > 0
    assert np.mean(changed == expected) >= 0.98, (changed.sum(), expected.sum())
    assert np.mean(np.any(np.asarray(r0["wrist"]) != np.asarray(r1["wrist"]), -1)) > 0.2


SPHERE_R = 0.3


@functools.lru_cache(maxsize=None)
def _sphere_caster(fovy, n):
    """Raycaster for a camera at the origin looking along -z and one sphere of radius SPHERE_R;
    the sphere centre is per-call data, so one compile serves every position."""
    xml = f"""<mujoco><worldbody>
      <camera name="cam" pos="0 0 0" xyaxes="1 0 0 0 1 0" fovy="{fovy}"/>
      <geom type="sphere" size="{SPHERE_R}"/>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    cast = jax.jit(R.make_raycaster(m, ["cam"], n))
    return lambda c: cast(_Poses(np.asarray(c, np.float32)[None], np.eye(3, dtype=np.float32)[None],
                                 np.zeros((1, 3), np.float32), np.eye(3, dtype=np.float32)[None]))["cam"]


@settings(max_examples=8, deadline=None)
@given(x=st.floats(-0.6, 0.6), y=st.floats(-0.6, 0.6), dist=st.floats(0.8, 4.0),
       fovy=st.sampled_from([45.0, 90.0]))
def test_sphere_footprint_closed_form(x, y, dist, fovy):
    """Pixels covered by a sphere = pixels whose centre ray lies within the cone of half-angle
    asin(r/|c|) around the centre direction c (camera looks along -z, row 0 at the top)."""
    n = 24
    center = np.array([x, y, -dist])
    ids, _ = _sphere_caster(fovy, n)(center)
    th = math.tan(math.radians(fovy) / 2)
    c = ((np.arange(n) + 0.5) / n * 2 - 1) * th
    px, py = np.meshgrid(c, -c)
    rays = np.stack([px, py, -np.ones_like(px)], -1)
    cos = rays @ center / (np.linalg.norm(rays, axis=-1) * np.linalg.norm(center))
    expected = cos >= math.cos(math.asin(SPHERE_R / np.linalg.norm(center)))
    got = np.asarray(ids) == 0
    assert np.sum(got != expected) <= 1, (got.sum(), expected.sum())


def test_centred_sphere_pixel_count():
    """Sphere r at distance D on the axis, fovy 45, 64x64: a disc of radius
    tan(asin(r/D)) / tan(fovy/2) * 32 pixels; depth at the centre is D - r."""
    n, dist, fovy = 64, 1.2, 45.0
    ids, depth = _sphere_caster(fovy, n)((0.0, 0.0, -dist))
    rad_px = SPHERE_R / math.sqrt(dist ** 2 - SPHERE_R ** 2) / math.tan(math.radians(fovy / 2)) * n / 2
    assert (np.asarray(ids) == 0).sum() == pytest.approx(math.pi * rad_px ** 2, rel=0.03)
    mid = n // 2
    assert float(np.asarray(depth)[mid, mid]) == pytest.approx(dist - SPHERE_R, abs=2e-3)


def test_shadows_match_mj_ray(scene):
    """With shadows on, a pixel darkens exactly where an mj_ray from its hit point toward the light
    is blocked (and the surface faces the light)."""
    m = scene["m"]
    q = QPOS[1]
    opts = R.RenderOptions()
    light = np.asarray(opts.light_dir) / np.linalg.norm(opts.light_dir)
    dj = scene["fwd"](jnp.asarray(q))
    r_on = jax.jit(R.make_renderer(m, CAMS, N, shadows=True))(dj)
    r_off = scene["render"](dj)
    d = _mj_data(m, q)
    gid = np.zeros(1, np.int32)
    agree, total, n_shadow = 0, 0, 0
    for name in CAMS:
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
        ids, dist, normal = _mj_ray_cast(m, d, cid, N)
        th = math.tan(math.radians(m.cam_fovy[cid]) / 2)
        R_c = d.cam_xmat[cid].reshape(3, 3)
        dark = np.any(np.asarray(r_on[name]) != np.asarray(r_off[name]), -1)
        for i in range(N):
            for j in range(N):
                if ids[i, j] < 0:
                    continue
                v = R_c @ np.array([((j + 0.5) / N * 2 - 1) * th, (1 - (i + 0.5) / N * 2) * th, -1.0])
                v /= np.linalg.norm(v)
                p = d.cam_xpos[cid] + dist[i, j] * v + 1e-4 * normal[i, j]
                blocked = mujoco.mj_ray(m, d, p, light, _geomgroup(), 1, -1, gid) >= 0
                expect = blocked and normal[i, j] @ light > 0.02
                agree += expect == dark[i, j]
                total += 1
                n_shadow += expect
    assert n_shadow >= 5, "no shadows in view: the test would be vacuous"
    assert agree / total >= 0.97, (agree, total)


def test_vmap_equals_one_by_one(scene):
    qs = jnp.asarray(np.stack(QPOS))
    datas = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[scene["fwd"](q) for q in qs])
    batched = jax.jit(jax.vmap(R.make_renderer(scene["m"], CAMS, N)))(datas)
    chunked = jax.jit(jax.vmap(R.make_renderer(scene["m"], CAMS, N, pixel_chunks=2)))(datas)
    for k in CAMS:
        np.testing.assert_array_equal(np.asarray(batched[k]), np.asarray(chunked[k]))
    for b in range(len(QPOS)):
        single = scene["render"](scene["fwd"](qs[b]))
        for k in CAMS:
            assert batched[k].shape == (len(QPOS), N, N, 3)
            np.testing.assert_array_equal(np.asarray(batched[k][b]), np.asarray(single[k]))


def test_geom_size_override_matches_a_resized_model(scene):
    """``render(data, geom_size)`` with enlarged/shrunk primitives equals rendering a MuJoCo model
    whose geom_size was edited (independent: a new model and renderer), and differs from nominal."""
    m = scene["m"]
    scale = np.ones((m.ngeom, 3), np.float32)
    for name, f in (("box", 1.4), ("ball", 0.6), ("cyl", 1.3)):
        scale[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)] = f
    m2 = mujoco.MjModel.from_xml_string(primitives_xml())
    m2.geom_size[:] = m.geom_size * scale
    mujoco.mj_setConst(m2, mujoco.MjData(m2))
    mx2 = mjx.put_model(m2)
    data = mjx.forward(mx2, mjx.make_data(mx2).replace(qpos=jnp.asarray(QPOS[1])))
    ref = jax.jit(R.make_renderer(m2, CAMS, N))(data)
    got = jax.jit(lambda d, s: R.make_renderer(m, CAMS, N)(d, s))(data, jnp.asarray(m2.geom_size))
    nominal = scene["render"](data)
    for name in CAMS:
        assert np.mean(np.asarray(got[name]) == np.asarray(ref[name])) >= 0.999, name
    assert any(np.any(np.asarray(nominal[c]) != np.asarray(got[c])) for c in CAMS), "override had no effect"
    with pytest.raises(ValueError, match="geom_size has shape"):
        R.make_renderer(m, CAMS, N)(data, jnp.zeros((2, 3)))
