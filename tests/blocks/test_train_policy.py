"""experiments.blocks_train_policy --policy bc end to end: trains on demonstrations on disk, saves a
checkpoint that blocks_dataset can load, and reports outcome rates of the policy and of the
scripted controller on the same reset keys."""

import numpy as np

from experiments import blocks_train_policy as btp
from tests.blocks.test_bc import _synthetic
from unisafe_jax.data.trajectories import save_trajectories
from unisafe_jax.io import read_json


def test_bc_train_and_evaluate(tmp_path):
    traj, _ = _synthetic()
    save_trajectories(tmp_path / "demos", traj)
    res = btp.main(["--policy", "bc", "--data", str(tmp_path / "demos"), "--preset", "smoke",
                    "--eval-episodes", "2", "--out", str(tmp_path / "out")])
    info = read_json(tmp_path / "out" / "train_policy.json")
    assert (tmp_path / "out" / "policy" / "params.msgpack").exists()
    assert info["loss_last"] < info["loss_first"]
    for name in ("bc", "scripted"):
        r = res["eval"][name]
        assert r["n"] == 2
        parts = [r["success"], r["failure"], r["incompletion"]]
        assert all(0.0 <= x <= 1.0 for x in parts) and np.isclose(sum(parts), 1.0)
