"""Batched RGB renderer of the Dubins scene (jit + vmap, antialiased by supersampling).

The image shows the square ``[-view, view]^2`` (row 0 = top = ``y = +view``, column 0 =
``x = -view``) on a white background with

* the grey (#b3b3b3) disc of radius ``obstacle_radius`` at the origin (always: it is part of
  the scene, also in the OOD-only setting where it is not a failure),
* the purple (#BB96EB) bands ``|y| > band_y`` when ``failure == "bands"``,
* the purple rectangle when ``failure == "obstacle_rect"``,
* the car: a black arrow from ``(x, y)`` along ``theta`` (length 0.26, shaft half-width 0.025,
  head 0.12 long and 0.08 half-wide) plus a black dot (radius 0.05) at ``(x, y)``.

At 64x64 one pixel is 0.034 m, so the arrow is ~8 px long with a ~5 px wide head: the heading
is recognisable. Below 64 px the car is drawn ``64 / size`` times larger (:func:`car_scale`: at
32x32 a 0.52 m arrow and a 0.1 m dot, again ~8 px), so small images still show where the car
points; at 64 and 128 px (the paper's size) it is drawn at its true size. Each pixel averages ``supersample**2`` sub-pixel samples (default: an
effective 256x256 raster at 64 and 128 px, at most 4x4 sub-samples).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from unisafe_jax.envs.dubins_config import DubinsConfig, _check_state, check_failure

GREY = (0xB3, 0xB3, 0xB3)
PURPLE = (0xBB, 0x96, 0xEB)
WHITE = (255, 255, 255)
BLACK = (0, 0, 0)

ARROW_LENGTH = 0.26
SHAFT_HALF_WIDTH = 0.025
HEAD_LENGTH = 0.12
HEAD_HALF_WIDTH = 0.08
DOT_RADIUS = 0.05


def _sample_coords(size: int, ss: int, view: float):
    """World coordinates of the (size*ss)^2 sub-pixel sample centres: X, Y (size*ss, size*ss)."""
    n = size * ss
    c = (jnp.arange(n, dtype=jnp.float32) + 0.5) / n  # in (0, 1)
    xs = -view + 2.0 * view * c
    ys = view - 2.0 * view * c
    X, Y = jnp.meshgrid(xs, ys, indexing="xy")  # X varies along columns, Y along rows
    return X, Y


def _background(X, Y, failure: str, config: DubinsConfig):
    """Static scene (float32 RGB in [0, 1]) at the sample points: (n, n, 3)."""
    col = lambda c: jnp.asarray(c, jnp.float32) / 255.0
    img = jnp.broadcast_to(col(WHITE), X.shape + (3,))
    if failure == "bands":
        band = jnp.abs(Y) > config.band_y
        img = jnp.where(band[..., None], col(PURPLE), img)
    if failure == "obstacle_rect":
        (x0, y0), (x1, y1) = config.rect_min, config.rect_max
        rect = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        img = jnp.where(rect[..., None], col(PURPLE), img)
    disc = X * X + Y * Y < config.obstacle_radius ** 2
    img = jnp.where(disc[..., None], col(GREY), img)
    return img


def car_scale(size: int) -> float:
    """Sprite magnification at ``size`` px: 1 from 64 px up, ``64 / size`` below."""
    return max(1.0, 64.0 / float(size))


def _car_mask(X, Y, state, scale: float = 1.0):
    """Sub-pixel mask of the arrow + dot for one state (3,), sprite magnified ``scale``: bool (n, n)."""
    px, py, th = state[0], state[1], state[2]
    c, s = jnp.cos(th), jnp.sin(th)
    dx, dy = (X - px) / scale, (Y - py) / scale
    u = dx * c + dy * s          # along the heading
    w = -dx * s + dy * c         # across
    shaft_end = ARROW_LENGTH - HEAD_LENGTH
    shaft = (u >= 0.0) & (u <= shaft_end) & (jnp.abs(w) <= SHAFT_HALF_WIDTH)
    head = (u >= shaft_end) & (u <= ARROW_LENGTH) & (
        jnp.abs(w) <= HEAD_HALF_WIDTH * (ARROW_LENGTH - u) / HEAD_LENGTH)
    dot = dx * dx + dy * dy <= DOT_RADIUS ** 2
    return shaft | head | dot


def car_centroid(images, view: float = 1.1, dark: float = 0.5):
    """Where the car is drawn: the darkness-weighted centroid of an image's dark pixels, in metres.

    images (..., S, S, 3) in [0, 1] (float, e.g. decoded) or uint8 -> (xy (..., 2), mass (...)).
    A pixel's weight is ``clip(1 - luminance / dark, 0, 1)``: the black car counts, the grey disc
    (luminance 0.70), the purple bands (0.75) and the white background do not. ``mass`` is the
    summed weight in pixels (about 0 when no car is drawn: the centroid is then NaN)."""
    x = jnp.asarray(images)
    x = x.astype(jnp.float32) / 255.0 if x.dtype == jnp.uint8 else x.astype(jnp.float32)
    size = x.shape[-2]
    w = jnp.clip(1.0 - jnp.mean(x, -1) / dark, 0.0, 1.0)                       # (..., S, S)
    c = -view + 2.0 * view * (jnp.arange(size, dtype=jnp.float32) + 0.5) / size  # pixel centres
    mass = jnp.sum(w, (-2, -1))
    px = jnp.sum(w * c[None, :], (-2, -1)) / mass                              # columns: x
    py = jnp.sum(w * -c[:, None], (-2, -1)) / mass                             # rows: y (top = +view)
    ok = mass > 0.5
    xy = jnp.where(ok[..., None], jnp.stack([px, py], -1), jnp.nan)
    return xy, mass


def default_supersample(size: int) -> int:
    """Sub-samples per pixel side: a raster >= 256 wide, at most 4 per side (64 -> 4, 128 -> 2)."""
    return max(1, min(4, -(-256 // size)))


@functools.partial(jax.jit, static_argnames=("size", "failure", "config", "supersample", "batch_size"))
def _render_flat(states, size: int, failure: str, config: DubinsConfig, supersample: int,
                 batch_size: int):
    X, Y = _sample_coords(size, supersample, config.view)
    bg = _background(X, Y, failure, config)

    def one(state):
        car = _car_mask(X, Y, state, car_scale(size))
        img = jnp.where(car[..., None], 0.0, bg)
        img = img.reshape(size, supersample, size, supersample, 3).mean(axis=(1, 3))
        return jnp.round(img * 255.0).astype(jnp.uint8)

    return jax.lax.map(one, states, batch_size=batch_size)


def render(states, size: int = 128, failure: str = "obstacle",
           config: DubinsConfig = DubinsConfig(), supersample: int | None = None,
           batch_size: int = 64) -> jax.Array:
    """Render states (..., 3) -> uint8 images (..., size, size, 3).

    ``failure`` picks the drawn failure geometry (see the module docstring). Internally the
    batch is processed ``batch_size`` images at a time (``lax.map``), so memory stays bounded;
    deterministic (no randomness).
    """
    check_failure(failure)
    if not isinstance(size, int) or size < 8:
        raise ValueError(f"render: size must be an int >= 8, got {size!r}")
    states = _check_state(states).astype(jnp.float32)
    ss = default_supersample(size) if supersample is None else int(supersample)
    if ss < 1:
        raise ValueError(f"render: supersample must be >= 1, got {supersample}")
    lead = states.shape[:-1]
    flat = states.reshape(-1, 3)
    if flat.shape[0] == 0:
        return jnp.zeros(lead + (size, size, 3), jnp.uint8)
    bs = max(1, min(int(batch_size), flat.shape[0]))
    out = _render_flat(flat, size=size, failure=failure, config=config, supersample=ss, batch_size=bs)
    return out.reshape(lead + (size, size, 3))
