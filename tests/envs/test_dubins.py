"""Dubins dynamics, margins and renderer against closed forms and simple pixel facts."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from unisafe_jax.envs import dubins as D

CFG = D.DubinsConfig()
floats = st.floats(-1.0, 1.0, allow_nan=False)
angles = st.floats(0.0, 2 * math.pi - 1e-3, allow_nan=False)


@settings(max_examples=20, deadline=None)
@given(x=floats, y=floats, th=angles, a=st.integers(0, 2), k=st.integers(1, 40))
def test_k_steps_match_geometric_sum(x, y, th, a, k):
    u = float(D.DISCRETE_ACTIONS[a])
    s = jnp.array([x, y, th], jnp.float32)
    for _ in range(k):
        s = D.step_discrete(s, jnp.int32(a))
    phi = CFG.dt * u
    d = CFG.v * CFG.dt
    if abs(phi) < 1e-12:
        ex, ey = x + k * d * math.cos(th), y + k * d * math.sin(th)
    else:  # sum_{i<k} e^{i(th + i phi)} in closed form
        z = complex(math.cos(th), math.sin(th)) * (1 - complex(math.cos(k * phi), math.sin(k * phi))) \
            / (1 - complex(math.cos(phi), math.sin(phi)))
        ex, ey = x + d * z.real, y + d * z.imag
    eth = (th + k * phi) % (2 * math.pi)
    np.testing.assert_allclose(np.asarray(s[:2]), [ex, ey], atol=2e-5)
    dth = abs((float(s[2]) - eth + math.pi) % (2 * math.pi) - math.pi)
    assert dth < 1e-4
    assert 0.0 <= float(s[2]) < 2 * math.pi


def test_continuous_action_is_clipped_and_batched():
    s = jnp.zeros((4, 5, 3))
    out = D.step(s, jnp.full((4, 5), 10.0))
    assert out.shape == (4, 5, 3)
    np.testing.assert_allclose(np.asarray(out[..., 2]), CFG.dt * CFG.u_max, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(D.step(s, -10.0)[..., 2]), 2 * math.pi - CFG.dt * CFG.u_max, rtol=1e-6)


@settings(max_examples=15, deadline=None)
@given(x=floats, y=floats, th=angles, u=st.floats(-1.25, 1.25), n=st.integers(-3, 3))
def test_theta_periodicity(x, y, th, u, n):
    a = D.step(jnp.array([x, y, th]), u)
    b = D.step(jnp.array([x, y, th + 2 * math.pi * n]), u)
    np.testing.assert_allclose(np.asarray(a[:2]), np.asarray(b[:2]), atol=2e-5)
    dth = abs((float(a[2]) - float(b[2]) + math.pi) % (2 * math.pi) - math.pi)
    assert dth < 1e-4
    for f in D.FAILURES:
        m = D.margin_fn(f)
        np.testing.assert_allclose(float(m(jnp.array([x, y, th]))), float(m(jnp.array([x, y, th + 1.0]))), atol=1e-6)


def test_margins_signed_distance():
    pts = jnp.array([[0.0, 0.0, 0.0], [0.8, 0.0, 1.0], [0.0, 0.9, 2.0], [0.75, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(np.asarray(D.margin_fn("obstacle")(pts)), [-0.5, 0.3, 0.4, 0.25, 0.5], atol=1e-6)
    np.testing.assert_allclose(np.asarray(D.margin_fn("bands")(pts)), [0.6, 0.6, -0.3, 0.6, 0.6], atol=1e-6)
    rect = np.asarray(D.margin_fn("obstacle_rect")(pts))
    assert rect[0] == pytest.approx(-0.5) and rect[3] == pytest.approx(-0.15)  # inside rect: 0.15 to its edges
    assert rect[4] == pytest.approx(0.1)                                       # 0.1 right of the rect
    with pytest.raises(ValueError, match="obstacle_rect"):
        D.margin_fn("wall")
    assert bool(D.in_box(jnp.array([1.0, -1.0, 0.0]))) and not bool(D.in_box(jnp.array([1.01, 0.0, 0.0])))


def test_bad_inputs():
    with pytest.raises(ValueError, match="shape"):
        D.step(jnp.zeros((4, 2)), 0.0)
    with pytest.raises(ValueError, match="integer"):
        D.step_discrete(jnp.zeros(3), jnp.float32(1.0))
    with pytest.raises(ValueError, match=r"a_idx must lie in \[0, 3\), got \[3, -1\]"):
        D.step_discrete(jnp.zeros((3, 3)), jnp.array([0, 3, -1]))
    inside_jit = jax.jit(D.step_discrete)(jnp.zeros((1, 3)), jnp.array([2]))   # traced: no host check
    assert inside_jit.shape == (1, 3)
    with pytest.raises(ValueError, match="unknown failure"):
        D.render(jnp.zeros((1, 3)), 64, failure="nope")


@pytest.mark.parametrize("size", [64, 128])
def test_render_shape_dtype_determinism(size):
    s = jnp.array([[[0.7, 0.0, 0.0], [-0.7, 0.3, 2.0], [0.1, -0.8, 4.0]],
                   [[0.7, 0.0, math.pi / 2], [0.0, 0.9, 1.0], [0.8, 0.8, 3.0]]])
    a = np.asarray(D.render(s, size))
    assert a.shape == (2, 3, size, size, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, np.asarray(D.render(s, size)))
    assert not np.array_equal(a[0, 0], a[1, 0])            # same position, two headings
    assert (a[0, 0, 0, 0] == 255).all()                     # white background
    np.testing.assert_array_equal(a[0, 0, size // 2, size // 2], [0xB3] * 3)  # grey disc centre
    b = np.asarray(D.render(s[0, :1], size, failure="bands"))
    np.testing.assert_array_equal(b[0, 1, size // 2], [0xBB, 0x96, 0xEB])   # purple band at the top


@pytest.mark.parametrize("theta", [0.3, 1.9, 3.5, 5.2])
def test_heading_recognisable_at_64(theta):
    """The dark pixels' centroid lies along the heading from the car's position."""
    x, y = 0.75, -0.7
    img = np.asarray(D.render(jnp.array([x, y, theta]), 64)).astype(float)
    dark = img.mean(-1) < 100
    rows, cols = np.nonzero(dark)
    px = -1.1 + 2.2 * (cols + 0.5) / 64
    py = 1.1 - 2.2 * (rows + 0.5) / 64
    ang = math.atan2(py.mean() - y, px.mean() - x)
    err = abs((ang - theta + math.pi) % (2 * math.pi) - math.pi)
    assert err < math.radians(20), err
