"""The supervised perception ceiling against planted targets: a square's position drawn in the frame is
read (held-out R² near 1), a target independent of the frame is not (R² near 0 or below, while the
training loss falls: memorised), and bad inputs are named."""
import jax
import numpy as np
import pytest

from unisafe_jax.evaluation.perception import PerceptionConfig, dubins_pose_frames, perception_ceiling
from unisafe_jax.world_model import world_model_preset

SPEC = (("image", (16, 16, 3), "uint8"),)
CFG = world_model_preset("smoke", SPEC, 1)


def _frames(n, seed):
    rng = np.random.default_rng(seed)
    pos = rng.integers(0, 12, size=(n, 2))
    img = np.zeros((n, 16, 16, 3), np.uint8)
    for i, (r, c) in enumerate(pos):
        img[i, r:r + 4, c:c + 4] = 255
    noise = rng.normal(size=(n, 1))
    return {"image": img}, np.concatenate([pos, noise], 1).astype(np.float32)


def test_a_drawn_position_is_read_and_a_frame_independent_target_is_not():
    obs, y = _frames(600, 0)
    obs_e, y_e = _frames(300, 1)
    res = perception_ceiling(CFG, jax.random.PRNGKey(0), obs, y, obs_e, y_e,
                             PerceptionConfig(steps=300, batch_size=64, lr=3e-3, milestones=(100,)),
                             names=("row", "col", "noise"))
    assert [r["step"] for r in res["rows"]] == [100, 300]
    last = res["rows"][-1]["r2"]
    assert last["row"] > 0.9 and last["col"] > 0.9
    assert last["noise"] < 0.1
    assert res["train_frames"] == 600 and res["eval_frames"] == 300
    again = perception_ceiling(CFG, jax.random.PRNGKey(0), obs, y, obs_e, y_e,
                               PerceptionConfig(steps=300, batch_size=64, lr=3e-3, milestones=(100,)),
                               names=("row", "col", "noise"))
    assert again["rows"] == res["rows"]                                        # deterministic given the key


def test_bad_inputs_are_named():
    obs, y = _frames(20, 0)
    with pytest.raises(ValueError, match="one frame per target row"):
        perception_ceiling(CFG, jax.random.PRNGKey(0), obs, y[:10], obs, y)
    with pytest.raises(ValueError, match="lack key 'image'"):
        perception_ceiling(CFG, jax.random.PRNGKey(0), {"front": obs["image"]}, y, obs, y)
    with pytest.raises(ValueError, match="differ in width"):
        perception_ceiling(CFG, jax.random.PRNGKey(0), obs, y, obs, y[:, :2])
    with pytest.raises(ValueError, match="milestones"):
        PerceptionConfig(steps=10, milestones=(20,))
    with pytest.raises(ValueError, match="milestones"):
        PerceptionConfig(steps=10, milestones=(1.5,))
    with pytest.raises(ValueError, match="lr"):
        PerceptionConfig(lr=0.0)


def test_dubins_pose_frames_keeps_valid_steps_and_encodes_the_heading():
    from unisafe_jax.data.trajectories import Trajectories

    state = np.zeros((2, 3, 3), np.float32)
    state[..., 2] = np.pi / 2
    state[1, :, 0] = [0.1, 0.2, 0.3]
    first = np.zeros((2, 3), bool)
    first[:, 0] = True
    last = np.zeros((2, 3), bool)
    last[0, 2] = last[1, 1] = True
    traj = Trajectories(obs={"image": np.zeros((2, 3, 16, 16, 3), np.uint8)}, action=np.zeros((2, 3, 1), np.float32),
                        label=np.ones((2, 3), np.int8), state=state, is_first=first, is_last=last,
                        length=np.array([3, 2], np.int32))
    obs, target = dubins_pose_frames(traj)
    assert obs["image"].shape == (5, 16, 16, 3) and target.shape == (5, 4)
    np.testing.assert_allclose(target[:, 2:], np.tile([0.0, 1.0], (5, 1)), atol=1e-6)
    np.testing.assert_allclose(target[3:, 0], [0.1, 0.2], atol=1e-6)
    with pytest.raises(ValueError, match="no 'front' observation"):
        dubins_pose_frames(traj, "front")
