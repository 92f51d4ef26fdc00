"""The reward head against a known reward function (closed form), its checks and its files."""

import dataclasses

import jax
import numpy as np
import pytest

from unisafe_jax.data.trajectories import Trajectories, load_trajectories, save_trajectories
from unisafe_jax.offline_rl.reward import RewardConfig, RewardModel, fit_reward, reward_dataset


def _rows(n_traj=100, t=40, seed=0):
    rng = np.random.default_rng(seed)
    feat = rng.normal(size=(n_traj * t, 6)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(n_traj * t, 2)).astype(np.float32)
    reward = (3.0 * feat[:, 0] - 2.0 * action[:, 1] ** 2 + 5.0).astype(np.float32)   # known r(z, a)
    group = np.repeat(np.arange(n_traj), t)
    return feat, action, reward, group


CFG = RewardConfig(hidden=(64, 64), steps=1500, batch_size=256, chunk_steps=500, lr=3e-3, holdout_fraction=0.2)


@pytest.fixture(scope="module")
def fitted():
    feat, action, reward, group = _rows()
    return fit_reward(CFG, jax.random.PRNGKey(0), feat, action, reward, group), (feat, action, reward, group)


def test_head_learns_a_known_reward_on_held_out_trajectories(fitted):
    head, _ = fitted
    m = head.metrics
    assert m["heldout_trajectories"] == 20 and m["heldout_rows"] == 20 * 40
    assert m["heldout_r2"] > 0.97, m
    # fresh inputs, in reward units (the head un-standardises): compare with the closed form
    f, a, r, _ = _rows(n_traj=5, seed=1)
    pred = np.asarray(head(f, a))
    assert np.sqrt(np.mean((pred - r) ** 2)) < 0.35 * np.std(r)
    assert abs(np.mean(pred) - np.mean(r)) < 0.2


def test_save_load_round_trip(fitted, tmp_path):
    head, (f, a, _, _) = fitted
    back = RewardModel.load(head.save(tmp_path / "reward"))
    np.testing.assert_allclose(np.asarray(back(f[:50], a[:50])), np.asarray(head(f[:50], a[:50])), rtol=1e-6)
    assert back.config == head.config and back.metrics["heldout_r2"] == head.metrics["heldout_r2"]


def test_bad_rows_are_refused():
    f, a, r, g = _rows(n_traj=2, t=4)
    with pytest.raises(ValueError, match="reward contains NaN"):
        fit_reward(CFG, jax.random.PRNGKey(0), f, a, np.where(np.arange(len(r)) == 3, np.nan, r), g)
    with pytest.raises(ValueError, match="need feat"):
        fit_reward(CFG, jax.random.PRNGKey(0), f, a[:-1], r, g)
    with pytest.raises(ValueError, match="holdout_fraction"):
        RewardConfig(holdout_fraction=1.0)


def _traj(n=3, t=5, reward=True):
    rng = np.random.default_rng(0)
    length = np.array([5, 3, 4][:n], np.int32)
    valid = np.arange(t)[None] < length[:, None]
    z = lambda x: np.where(valid.reshape(valid.shape + (1,) * (x.ndim - 2)), x, 0).astype(x.dtype)
    return Trajectories(obs={"v": z(rng.normal(size=(n, t, 2)).astype(np.float32))},
                        action=z(rng.normal(size=(n, t, 2)).astype(np.float32)),
                        label=z(np.ones((n, t), np.int8)), state=np.zeros((n, t, 1), np.float32),
                        is_first=np.arange(t)[None].repeat(n, 0) == 0,
                        is_last=np.arange(t)[None] == (length[:, None] - 1), length=length,
                        reward=z(rng.normal(size=(n, t)).astype(np.float32)) if reward else None)


def test_trajectories_keep_rewards_on_disk_and_through_select(tmp_path):
    traj = _traj()
    back = load_trajectories(save_trajectories(tmp_path / "d", traj))
    np.testing.assert_array_equal(back.reward, traj.reward)
    np.testing.assert_array_equal(back.select(np.array([2])).reward, traj.reward[2:3])
    assert load_trajectories(save_trajectories(tmp_path / "e", _traj(reward=False))).reward is None
    with pytest.raises(ValueError, match="reward must be float32"):
        save_trajectories(tmp_path / "f", dataclasses.replace(traj, reward=traj.reward[:, :2]))


def test_concatenate_pads_rewards_and_refuses_a_mix():
    from unisafe_jax.data.trajectories import concatenate

    a, b = _traj(), _traj(n=2, t=5)
    b = b.select(np.arange(2))
    short = dataclasses.replace(b, **{k: np.asarray(getattr(b, k))[:, :4] for k in
                                     ("action", "label", "state", "is_first", "is_last", "reward")},
                                obs={"v": np.asarray(b.obs["v"])[:, :4]}, length=np.array([4, 3], np.int32))
    short = dataclasses.replace(short, is_last=np.arange(4)[None] == (short.length[:, None] - 1))
    cat = concatenate([a, short])
    assert cat.reward.shape == (5, 5)
    np.testing.assert_array_equal(cat.reward[3:, :4], short.reward)
    np.testing.assert_array_equal(cat.reward[3:, 4], 0.0)
    with pytest.raises(ValueError, match="some parts have rewards"):
        concatenate([a, _traj(reward=False)])


def test_reward_dataset_rows_and_a_dataset_without_rewards():
    traj = _traj()

    class FakeWM:           # encode -> feat = the observation itself
        def encode(self, tr, key=None):
            return {"feat": np.asarray(tr.obs["v"])}
    rows = reward_dataset(FakeWM(), traj)
    # transitions t < length - 1 of lengths 5, 3, 4 (the last step's action came after the episode)
    assert rows["feat"].shape == (9, 2) and rows["reward"].shape == (9,)
    np.testing.assert_array_equal(rows["group"], np.repeat([0, 1, 2], [4, 2, 3]))
    np.testing.assert_array_equal(rows["reward"][4:6], traj.reward[1, :2])
    np.testing.assert_array_equal(rows["action"][6:9], traj.action[2, :3])
    np.testing.assert_array_equal(rows["feat"][:4], traj.obs["v"][0, :4])
    with pytest.raises(ValueError, match="carry no reward"):
        reward_dataset(FakeWM(), _traj(reward=False))
