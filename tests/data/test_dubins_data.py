"""Dubins collection: dynamics consistency, expert safety, splits, on-disk round trip."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.data import dubins as DD
from unisafe_jax.data.trajectories import load_trajectories, save_trajectories
from unisafe_jax.envs import dubins as D
from unisafe_jax.groundtruth.grid import solve_dubins

SIZE = 32   # small images keep the test fast; the renderer is tested in tests/envs


@pytest.fixture(scope="module")
def gt_obstacle():
    return solve_dubins("obstacle", (17, 17, 17), refine=(3, 6))


@pytest.fixture(scope="module")
def gt_bands():
    return solve_dubins("bands", (17, 17, 17), refine=(3, 6))


@pytest.fixture(scope="module")
def obstacle_splits(gt_obstacle):
    return DD.make_dubins_dataset("obstacle", 10, 4, 7, image_size=SIZE, seed=3, gt=gt_obstacle, num_id_eval=5)


def _np_step(s, a):
    """Independent numpy Dubins step (paper's equations)."""
    u = np.array([-1.25, 0.0, 1.25])[a]
    return np.stack([s[..., 0] + 0.05 * np.cos(s[..., 2]), s[..., 1] + 0.05 * np.sin(s[..., 2]),
                     np.mod(s[..., 2] + 0.05 * u, 2 * np.pi)], -1)


def _check_structure(traj, setting):
    n, t = traj.label.shape
    L = np.asarray(traj.length)
    st = np.asarray(traj.state, np.float64)
    m = traj.valid_mask()
    assert traj.obs["image"].shape == (n, t, SIZE, SIZE, 3) and traj.obs["image"].dtype == np.uint8
    inside = (np.abs(st[..., 0]) <= 1) & (np.abs(st[..., 1]) <= 1)
    last = np.arange(t)[None] == (L[:, None] - 1)
    assert inside[m & ~last].all(), "only the last step may leave the box"
    assert (~inside[last] | (L == t)).all(), "a trajectory went on after leaving the box"
    trans = (np.arange(t)[None] < (L[:, None] - 1))[:, :-1]
    a = traj.action.argmax(-1)
    nxt = _np_step(st[:, :-1], a[:, :-1])
    d = np.abs(nxt - st[:, 1:])
    d[..., 2] = np.minimum(d[..., 2], 2 * np.pi - d[..., 2])
    assert d[trans].max() < 1e-4                                   # recorded transitions are true ones
    np.testing.assert_allclose(traj.action.sum(-1)[m], 1.0)
    assert (traj.action[~m] == 0).all() and (traj.obs["image"][~m] == 0).all()
    lab = np.where(np.asarray(D.margin_fn(DD.setting_failure(setting))(jnp.asarray(st))) < 0, -1, 1)
    np.testing.assert_array_equal(traj.label[m], lab[m])
    # images are the renderer's
    np.testing.assert_array_equal(traj.obs["image"][0, 1],
                                  np.asarray(D.render(jnp.asarray(st[0, 1], jnp.float32), SIZE,
                                                      "bands" if setting == "ood_only" else "obstacle")))


def test_obstacle_splits(obstacle_splits, gt_obstacle):
    tr, cal, ide = obstacle_splits["train"], obstacle_splits["calibration"], obstacle_splits["id_eval"]
    assert set(obstacle_splits) == {"train", "calibration", "id_eval"}
    assert tr.num == 14 and cal.num == 7 and tr.meta["num_random"] == 4 and cal.meta["num_random"] == 2
    assert ide.num == 5 and ide.meta["num_random"] == 1 and ide.meta["split"] == "id_eval"   # same mixture
    for t in (tr, cal, ide):
        _check_structure(t, "obstacle")
    assert not np.array_equal(tr.state[:7], cal.state[:7])     # held out, not copies
    assert not np.array_equal(ide.state[:5], cal.state[:5])
    exp = tr.select(np.arange(10))
    v = np.asarray(gt_obstacle.value(jnp.asarray(exp.state)))
    assert (v[exp.valid_mask()] >= 0).all(), "expert entered the GT-unsafe set"
    assert (exp.label[exp.valid_mask()] == 1).all()
    rnd = tr.select(np.arange(10, 14))
    s0 = rnd.state[:, 0]
    assert (np.maximum(np.abs(s0[:, 0]), np.abs(s0[:, 1])) >= 0.5).all()
    stats = DD.dataset_stats(obstacle_splits, gt_obstacle)
    assert stats["trajectories"] == {"train": 14, "calibration": 7, "id_eval": 5}
    # the default id_eval size is a fifth of calibration; 0 asks for none
    assert set(DD.make_dubins_dataset("obstacle", 2, 0, 5, image_size=8, gt=gt_obstacle, max_len=5)) == \
        {"train", "calibration", "id_eval"}
    assert set(DD.make_dubins_dataset("obstacle", 2, 0, 5, image_size=8, gt=gt_obstacle, max_len=5,
                                      num_id_eval=0)) == {"train", "calibration"}
    assert stats["transitions"]["train"] == int((tr.length - 1).sum())


def test_policy_subset_picks_each_policys_trajectories(obstacle_splits, gt_obstacle):
    tr = obstacle_splits["train"]
    exp, rnd = DD.policy_subset(tr, "expert"), DD.policy_subset(tr, "random")
    assert (exp.num, rnd.num) == (10, 4) and DD.policy_subset(tr, "all") is tr
    # the expert never fails and starts heading roughly to the origin; random starts lie outside |x|, |y| < 0.5
    assert (exp.label[exp.valid_mask()] == 1).all()
    assert (np.maximum(np.abs(rnd.state[:, 0, 0]), np.abs(rnd.state[:, 0, 1])) >= 0.5).all()
    np.testing.assert_array_equal(np.concatenate([exp.state, rnd.state]), tr.state)
    with pytest.raises(ValueError, match="expert or random"):
        DD.policy_subset(tr, "mixture")
    with pytest.raises(ValueError, match="meta"):
        DD.policy_subset(tr.select(np.arange(5)), "expert")          # meta no longer matches the rows
    expert_only = DD.make_dubins_dataset("obstacle", 2, 0, 5, image_size=8, gt=gt_obstacle, max_len=5)["train"]
    with pytest.raises(ValueError, match="no random"):
        DD.policy_subset(expert_only, "random")


def test_expert_rarely_rejected(gt_obstacle):
    tr = DD.collect_expert(jax.random.PRNGKey(5), gt_obstacle, 100, image_size=8)
    assert tr.meta["rejected"] <= 5
    s0 = tr.state[:, 0]
    toward = np.arctan2(-s0[:, 1], -s0[:, 0])
    dev = np.abs((s0[:, 2] - toward + math.pi) % (2 * math.pi) - math.pi)
    assert 0.4 < np.median(dev) < 1.2     # N(0,1) heading noise: median |noise| = 0.67 (before rejection)


def test_ood_only(gt_bands):
    d = DD.make_dubins_dataset("ood_only", 6, 0, 4, image_size=SIZE, seed=1, gt=gt_bands, num_ood_eval=5)
    assert set(d) == {"train", "calibration", "id_eval", "ood_eval"}
    for name in ("train", "calibration"):
        _check_structure(d[name], "ood_only")
        assert (d[name].label[d[name].valid_mask()] == 1).all(), "OOD-only data entered the bands"
    ev = d["ood_eval"]
    _check_structure(ev, "ood_only")
    assert ((ev.label == -1) & ev.valid_mask()).any(1).all()
    assert ev.meta["evaluation_only"]


def test_round_trip_and_corruption(obstacle_splits, tmp_path):
    tr = obstacle_splits["train"]
    save_trajectories(tmp_path / "train", tr)
    back = load_trajectories(tmp_path / "train")
    for k, v in tr.arrays().items():
        np.testing.assert_array_equal(np.asarray(back.arrays()[k]), v)
    assert back.meta["setting"] == "obstacle" and back.meta["action_values"] == [-1.25, 0.0, 1.25]
    img = tmp_path / "train" / "obs.image.npy"
    data = img.read_bytes()
    img.write_bytes(data[:-100])
    with pytest.raises(ValueError, match="obs.image.npy"):
        load_trajectories(tmp_path / "train")
    save_trajectories(tmp_path / "t2", tr)
    lab = tmp_path / "t2" / "label.npy"
    np.save(lab, np.zeros((tr.num, tr.max_len - 1), np.int8))
    with pytest.raises(ValueError, match="label.npy"):
        load_trajectories(tmp_path / "t2")


def test_bad_arguments(gt_obstacle, gt_bands):
    with pytest.raises(ValueError, match="unknown setting"):
        DD.make_dubins_dataset("lava", 2, gt=gt_obstacle)
    with pytest.raises(ValueError, match="num_random"):
        DD.make_dubins_dataset("ood_only", 2, 3, gt=gt_bands)
    with pytest.raises(ValueError, match="failure 'bands'"):
        DD.make_dubins_dataset("ood_only", 2, 0, gt=gt_obstacle)
    with pytest.raises(ValueError, match="positive"):
        DD.collect_random(jax.random.PRNGKey(0), 0)


def test_persistence_repeats_actions_at_the_predicted_rate():
    """Monte Carlo vs the closed form: a step repeats its predecessor with probability
    p + (1 - p) / 3 (kept, or drawn equal by chance); p = 0 is the i.i.d. stream (1 / 3)."""
    from unisafe_jax.data.dubins import collect_random

    for p in (0.0, 0.8):
        t = collect_random(jax.random.PRNGKey(3), 64, image_size=16, persistence=p)
        a, v = np.argmax(t.action, -1), t.valid_mask()
        rate = ((a[:, 1:] == a[:, :-1]) & v[:, 1:]).sum() / v[:, 1:].sum()
        n = v[:, 1:].sum()
        expect = p + (1 - p) / 3
        assert abs(rate - expect) < 4 * np.sqrt(expect * (1 - expect) / n) + 0.02, (p, rate, n)
    with pytest.raises(ValueError, match="persistence"):
        collect_random(jax.random.PRNGKey(3), 4, image_size=16, persistence=1.0)
