"""Grid value iteration against brute force, hj_reachability and closed-loop invariance."""

import itertools
import math
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.envs import dubins as D
from unisafe_jax.groundtruth.grid import GroundTruth, load_groundtruth, solve_dubins

GRID = (34, 34, 34)     # auto refine (3, 3): internal 100 x 100 x 102


@pytest.fixture(scope="module")
def gt_obstacle():
    return solve_dubins("obstacle", GRID)


def _nodes(gt):
    return jnp.stack(jnp.meshgrid(gt.x, gt.y, gt.theta, indexing="ij"), -1)


def test_converged_and_below_margin(gt_obstacle):
    gt = gt_obstacle
    assert gt.info["converged"] and gt.info["iterations"] < 200
    l = np.asarray(D.margin_fn("obstacle")(_nodes(gt)))
    assert (np.asarray(gt.values) <= l + 1e-6).all()
    assert 0.6 < gt.safe_fraction() < 0.9
    assert not gt.values.shape != GRID


def test_value_periodic_in_theta(gt_obstacle):
    s = jax.random.uniform(jax.random.PRNGKey(0), (500, 3), minval=-1.0, maxval=1.0) * jnp.array([1, 1, 7.0])
    for n in (-1, 1, 3):
        np.testing.assert_allclose(np.asarray(gt_obstacle.value(s)),
                                   np.asarray(gt_obstacle.value(s + jnp.array([0, 0, 2 * math.pi * n]))), atol=1e-5)


def test_finite_horizon_matches_brute_force():
    """k-step value by exhaustive search over all 3^k action sequences (no grid)."""
    k = 6
    gt = solve_dubins("obstacle", (34, 34, 34), horizon=k * 0.05)
    assert gt.info["iterations"] == k
    s0 = jax.random.uniform(jax.random.PRNGKey(1), (300, 3), minval=jnp.array([-0.9, -0.9, 0.0]),
                            maxval=jnp.array([0.9, 0.9, 2 * math.pi]))
    m = D.margin_fn("obstacle")
    seqs = jnp.array(list(itertools.product(range(3), repeat=k)), jnp.int32)   # (3^k, k)

    @jax.jit
    def brute(s0):
        s = jnp.broadcast_to(s0, (seqs.shape[0],) + s0.shape)

        def body(carry, a):
            s, worst = carry
            s = D.step_discrete(s, jnp.broadcast_to(a[:, None], s.shape[:-1]))
            return (s, jnp.minimum(worst, m(s))), None

        (_, worst), _ = jax.lax.scan(body, (s, m(s)), seqs.T)
        return worst.max(0)

    best = brute(s0)
    err = np.abs(np.asarray(gt.value(s0)) - np.asarray(best))
    assert err.max() < 0.02, err.max()
    # horizon 0 is the margin itself, and longer horizons are never larger
    g0 = solve_dubins("obstacle", (17, 17, 17), horizon=0.0, refine=(1, 1))
    np.testing.assert_allclose(np.asarray(g0.values), np.asarray(D.margin_fn("obstacle")(_nodes(g0))), atol=1e-6)


def test_agrees_with_hj_reachability():
    from unisafe_jax.groundtruth.hj_reference import safe_set_iou, solve_hj
    grid = (21, 21, 21)
    ours = solve_dubins("obstacle", grid)
    ref = solve_hj("obstacle", grid, horizon=2.0)
    iou = safe_set_iou(ours.values, ref)
    print(f"safe-set IoU vs hj_reachability on 21^3: {iou:.4f}")
    assert iou > 0.97


def test_invariance_following_safe_action(gt_obstacle):
    gt = gt_obstacle
    s = jax.random.uniform(jax.random.PRNGKey(2), (6000, 3), minval=jnp.array([-1.0, -1.0, 0.0]),
                           maxval=jnp.array([1.0, 1.0, 2 * math.pi]))
    s = s[np.asarray(gt.value(s)) >= 0][:3000]
    m = D.margin_fn("obstacle")

    @jax.jit
    def rollout(s):
        def body(s, _):
            s = D.step_discrete(s, gt.safe_action(s))
            return s, m(s)
        return jax.lax.scan(body, s, None, length=500)[1].min(0)

    rate = float((np.asarray(rollout(s)) < 0).mean())
    print(f"invariance failure rate over {len(s)} GT-safe states x 500 steps: {rate:.4%}")
    assert rate < 0.005


def test_save_load_and_rejections(gt_obstacle, tmp_path):
    p = gt_obstacle.save(tmp_path / "gt.npz")
    g = load_groundtruth(p)
    np.testing.assert_array_equal(np.asarray(g.values), np.asarray(gt_obstacle.values))
    assert g.failure == "obstacle" and g.config == gt_obstacle.config
    s = jnp.array([[0.3, 0.8, 1.0], [-0.9, 0.1, 5.0]])
    np.testing.assert_allclose(np.asarray(g.value(s)), np.asarray(gt_obstacle.value(s)))
    np.testing.assert_array_equal(np.asarray(g.safe_action(s)), np.asarray(gt_obstacle.safe_action(s)))
    data = p.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="trunc.npz"):
        load_groundtruth(tmp_path / "trunc.npz")
    with np.load(p) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["value"] = arrays["value"][:, :, :-1]
    np.savez(tmp_path / "shape.npz", **arrays)
    with pytest.raises(ValueError, match="shape"):
        load_groundtruth(tmp_path / "shape.npz")
    with pytest.raises(FileNotFoundError):
        load_groundtruth(tmp_path / "missing.npz")


def test_bad_arguments():
    with pytest.raises(ValueError, match="choose one of"):
        solve_dubins("lava", (17, 17, 17))
    with pytest.raises(ValueError, match=">= 3"):
        solve_dubins("obstacle", (2, 17, 17))
    with pytest.raises(ValueError, match="tol"):
        solve_dubins("obstacle", (5, 5, 5), tol=0.0)
    with pytest.raises(ValueError, match="refine"):
        solve_dubins("obstacle", (5, 5, 5), refine=(0, 1))
    assert isinstance(solve_dubins("bands", 9, refine=(1, 1), horizon=0.1), GroundTruth)
