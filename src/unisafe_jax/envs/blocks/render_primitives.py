"""Analytic ray-primitive distances for the ray-cast renderer (MuJoCo geom conventions).

Every ``_hit_*`` takes the ray origin ``o`` and unit direction ``d`` in the geom's frame, each as
a tuple of three broadcastable float32 component arrays, and the geom size components ``s``
(MuJoCo's ``geom_size``: sphere r; capsule/cylinder r, half-length; ellipsoid/box half-sizes;
plane half-extents, 0 = infinite, front face +z only). They return the distance of the nearest
hit with t >= 0, inf for a miss (a camera inside a geom sees nothing of that geom).
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco

_T = mujoco.mjtGeom
PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH = (
    int(_T.mjGEOM_PLANE), int(_T.mjGEOM_SPHERE), int(_T.mjGEOM_CAPSULE), int(_T.mjGEOM_ELLIPSOID),
    int(_T.mjGEOM_CYLINDER), int(_T.mjGEOM_BOX), int(_T.mjGEOM_MESH))
EPS = 1e-6
_EPS = EPS


def _quad_near(a, b, c):
    """Smallest non-negative root of a t^2 + 2 b t + c = 0, inf if none."""
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / jnp.where(jnp.abs(a) > _EPS * _EPS, a, _EPS * _EPS)
    t0 = (-b - sq) * inv_a
    t1 = (-b + sq) * inv_a
    t = jnp.where(t0 >= 0.0, t0, jnp.where(t1 >= 0.0, t1, jnp.inf))
    return jnp.where(disc >= 0.0, t, jnp.inf)


def _hit_plane(o, d, s):
    ox, oy, oz = o
    dx, dy, dz = d
    t = -oz / jnp.where(dz < -_EPS, dz, -_EPS)
    x, y = ox + t * dx, oy + t * dy
    ok = (dz < -_EPS) & (t >= 0.0)
    ok &= (s[0] <= 0.0) | (jnp.abs(x) <= s[0])
    ok &= (s[1] <= 0.0) | (jnp.abs(y) <= s[1])
    return jnp.where(ok, t, jnp.inf)


def _hit_sphere(o, d, s):
    ox, oy, oz = o
    dx, dy, dz = d
    return _quad_near(1.0, ox * dx + oy * dy + oz * dz, ox * ox + oy * oy + oz * oz - s[0] * s[0])


def _hit_ellipsoid(o, d, s):
    ix, iy, iz = 1.0 / s[0], 1.0 / s[1], 1.0 / s[2]
    ox, oy, oz = o[0] * ix, o[1] * iy, o[2] * iz
    dx, dy, dz = d[0] * ix, d[1] * iy, d[2] * iz
    return _quad_near(dx * dx + dy * dy + dz * dz, ox * dx + oy * dy + oz * dz,
                      ox * ox + oy * oy + oz * oz - 1.0)


def _side_entry(o, d, r):
    """Entry distance into the infinite z-axis cylinder of radius r (may be < 0; -huge if the ray
    is parallel to the axis) and whether the line meets the cylinder at all."""
    ox, oy, _ = o
    dx, dy, _ = d
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, 1e-12)
    return t, disc >= 0.0


def _hit_capsule(o, d, s):
    """Side of the cylinder if entered between the caps, else only the cap sphere on the side
    where the ray enters the infinite cylinder (a capsule lies inside that cylinder)."""
    r, h = s[0], s[1]
    ox, oy, oz = o
    dx, dy, dz = d
    t_side, meets = _side_entry(o, d, r)
    y = oz + t_side * dz
    body = (jnp.abs(y) <= h) & (t_side >= 0.0)
    ozc = oz - jnp.where(y > 0.0, h, -h)
    b = ox * dx + oy * dy + ozc * dz
    disc = b * b - (ox * ox + oy * oy + ozc * ozc - r * r)
    t_cap = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    t = jnp.where(body, t_side, jnp.where((disc >= 0.0) & (t_cap >= 0.0), t_cap, jnp.inf))
    return jnp.where(meets, t, jnp.inf)


def _hit_cylinder(o, d, s):
    """Side if entered between the discs, else only the disc on the entry side."""
    r, h = s[0], s[1]
    ox, oy, oz = o
    dx, dy, dz = d
    t_side, meets = _side_entry(o, d, r)
    y = oz + t_side * dz
    body = (jnp.abs(y) <= h) & (t_side >= 0.0)
    inv_dz = 1.0 / jnp.where(jnp.abs(dz) > _EPS, dz, _EPS)
    t_cap = (jnp.where(y > 0.0, h, -h) - oz) * inv_dz
    x2, y2 = ox + t_cap * dx, oy + t_cap * dy
    cap = (t_cap >= 0.0) & (x2 * x2 + y2 * y2 <= r * r) & (jnp.abs(dz) > _EPS)
    t = jnp.where(body, t_side, jnp.where(cap, t_cap, jnp.inf))
    return jnp.where(meets, t, jnp.inf)


def _hit_box(o, d, s):
    tnear, tfar = -jnp.inf, jnp.inf
    for k in range(3):                # slab test per axis
        inv = 1.0 / jnp.where(jnp.abs(d[k]) > _EPS, d[k], _EPS)
        t1 = (-s[k] - o[k]) * inv
        t2 = (s[k] - o[k]) * inv
        tnear = jnp.maximum(tnear, jnp.minimum(t1, t2))
        tfar = jnp.minimum(tfar, jnp.maximum(t1, t2))
    t = jnp.where(tnear >= 0.0, tnear, tfar)
    return jnp.where((tnear <= tfar) & (tfar >= 0.0), t, jnp.inf)


HIT = {PLANE: _hit_plane, SPHERE: _hit_sphere, CAPSULE: _hit_capsule, ELLIPSOID: _hit_ellipsoid,
        CYLINDER: _hit_cylinder, BOX: _hit_box}

