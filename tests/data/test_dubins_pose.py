"""unisafe_jax.data.dubins_pose: the state-observation control's vectors, against the state they come
from (closed form) and, for the noise, against its stated distribution (Monte Carlo)."""

import numpy as np
import pytest

from unisafe_jax.data.dubins_pose import POSE_KEY, pose_observations
from unisafe_jax.data.trajectories import Trajectories


def _traj(n=64, t_len=50, seed=0):
    rng = np.random.default_rng(seed)
    length = rng.integers(2, t_len + 1, n).astype(np.int32)
    valid = np.arange(t_len)[None] < length[:, None]
    states = np.stack([rng.uniform(-1, 1, (n, t_len)), rng.uniform(-1, 1, (n, t_len)),
                       rng.uniform(0, 2 * np.pi, (n, t_len))], -1).astype(np.float32) * valid[..., None]
    acts = rng.integers(0, 3, (n, t_len))
    return Trajectories(obs={"image": np.zeros((n, t_len, 4, 4, 3), np.uint8)},
                        action=np.eye(3, dtype=np.float32)[acts] * valid[..., None],
                        label=valid.astype(np.int8), state=states,
                        is_first=np.broadcast_to(np.arange(t_len) == 0, (n, t_len)).copy(),
                        is_last=np.arange(t_len)[None] == length[:, None] - 1, length=length,
                        meta={"env": "dubins"})


def test_clean_pose_is_the_state_and_zero_past_the_end():
    tr = _traj()
    got = pose_observations(tr)
    v, m, s = got.obs[POSE_KEY], tr.valid_mask(), tr.state
    assert set(got.obs) == {POSE_KEY} and v.shape == s.shape[:2] + (4,) and v.dtype == np.float32
    np.testing.assert_allclose(v[m], np.stack([s[m][:, 0], s[m][:, 1], np.cos(s[m][:, 2]), np.sin(s[m][:, 2])], -1),
                               atol=1e-6)
    assert not v[~m].any()
    np.testing.assert_array_equal(got.action, tr.action)          # everything else is the trajectories'
    np.testing.assert_array_equal(got.state, tr.state)
    xy = pose_observations(tr, heading=False).obs[POSE_KEY]
    assert xy.shape[-1] == 2
    np.testing.assert_allclose(xy[m], s[m][:, :2], atol=1e-6)
    assert got.meta["observation"]["kind"] == "pose" and tr.meta == {"env": "dubins"}   # input untouched


def test_noise_has_the_stated_spread_and_reproduces():
    tr = _traj(n=200, t_len=100)
    m, s = tr.valid_mask(), tr.state
    got = pose_observations(tr, heading_noise=30.0, position_noise=0.05, seed=3)
    v = got.obs[POSE_KEY][m]
    np.testing.assert_allclose(np.hypot(v[:, 2], v[:, 3]), 1.0, atol=1e-5)   # still a unit heading vector
    dth = np.angle(np.exp(1j * (np.arctan2(v[:, 3], v[:, 2]) - s[m][:, 2])))   # wrapped to (-pi, pi]
    n = len(dth)
    assert n > 5000
    # N(0, 30 deg): the sample std within 5 % (its standard error is ~1 % at this n), mean within 4 SE
    assert abs(np.rad2deg(dth.std()) / 30.0 - 1) < 0.05
    assert abs(np.rad2deg(dth.mean())) < 4 * 30.0 / np.sqrt(n)
    dxy = v[:, :2] - s[m][:, :2]
    assert np.all(np.abs(dxy.std(0) / 0.05 - 1) < 0.05) and np.all(np.abs(dxy.mean(0)) < 4 * 0.05 / np.sqrt(n))
    np.testing.assert_array_equal(pose_observations(tr, heading_noise=30.0, position_noise=0.05, seed=3).obs[POSE_KEY],
                                  got.obs[POSE_KEY])
    assert not np.array_equal(pose_observations(tr, heading_noise=30.0, seed=4).obs[POSE_KEY],
                              pose_observations(tr, heading_noise=30.0, seed=3).obs[POSE_KEY])


@pytest.mark.parametrize("kw, match", [(dict(heading_noise=-1.0), "heading_noise"),
                                       (dict(position_noise=float("nan")), "position_noise"),
                                       (dict(heading_noise=5.0, heading=False), "heading=True")])
def test_bad_arguments_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        pose_observations(_traj(n=4, t_len=5), **kw)


def test_a_non_dubins_state_is_refused():
    tr = _traj(n=4, t_len=5)
    bad = Trajectories(**{**tr.__dict__, "state": np.zeros((4, 5, 7), np.float32)})
    with pytest.raises(ValueError, match=r"\(N, T, 3\)"):
        pose_observations(bad)
