"""Issue 31: run directories record what produced them, a rerun with another configuration into the same
--out is refused (no stale splits), a second concurrent writer is refused, files keep the umask, a
failed dataset write leaves no temporary; CLI inputs checked before any work or write."""

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from unisafe_jax.cli import OutDirConflict, OutDirInUse, claim_out_dir

ROOT = Path(__file__).resolve().parents[1]


def _dataset(out, *extra):
    from experiments import dubins_dataset

    return dubins_dataset.main(["--preset", "smoke", "--out", str(out), "--num-expert", "2", "--num-calibration", "2",
                                "--num-id-eval", "0", "--grid", "9", "--max-len", "20", *extra])


def test_a_rerun_with_another_setting_is_refused_and_leaves_no_stale_split(tmp_path):
    out = tmp_path / "data"
    _dataset(out, "--setting", "ood_only", "--num-ood-eval", "2")
    assert (out / "ood_eval").is_dir()
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["producer"] == "experiments.dubins_dataset" and prov["config"]["setting"] == "ood_only"
    with pytest.raises(OutDirConflict, match=r"setting: 'ood_only' -> 'obstacle'.*new --out"):
        _dataset(out, "--setting", "obstacle")
    assert json.loads((out / "dataset.json").read_text())["setting"] == "ood_only"   # nothing was overwritten
    claim_out_dir(out, prov["config"], producer="experiments.dubins_dataset")         # the same run again: fine


def test_another_producer_into_the_same_out_is_refused(tmp_path):
    claim_out_dir(tmp_path, {"a": 1}, producer="experiments.one")
    with pytest.raises(OutDirConflict, match="'experiments.one', not 'experiments.two'"):
        claim_out_dir(tmp_path, {"a": 1}, producer="experiments.two")
    claim_out_dir(tmp_path, {"a": 2}, producer="experiments.one", on_change="history")   # a stage-cached pipeline
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov["config"] == {"a": 2} and prov["history"][0]["config"] == {"a": 1}


_HOLD = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
os.pwrite(fd, b"pid %d, experiments.dubins_dataset" % os.getpid(), 0)
print("locked", flush=True)
time.sleep(60)
"""


def test_a_second_concurrent_writer_is_refused(tmp_path):
    out = tmp_path / "data"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out / ".lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(OutDirInUse, match=rf"being written by another run \(pid {holder.pid}"):
            _dataset(out)
        assert not (out / "dataset.json").exists() and not (out / "groundtruth.npz").exists()
    finally:
        holder.kill()
        holder.wait()


def test_files_keep_the_users_umask(tmp_path):
    from unisafe_jax.io import atomic_save_npz, write_json

    old = os.umask(0o022)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
        atomic_save_npz(tmp_path / "b.npz", x=np.zeros(2))
        os.umask(0o077)
        write_json(tmp_path / "c.json", {"x": 1})
    finally:
        os.umask(old)
    mode = lambda p: (tmp_path / p).stat().st_mode & 0o777
    assert mode("a.json") == 0o644 and mode("b.npz") == 0o644 and mode("c.json") == 0o600


def test_a_failed_dataset_write_leaves_no_temporary(tmp_path, monkeypatch):
    from unisafe_jax.data import trajectories as T

    traj = _tiny_trajectories()
    real = np.save

    def full_disk(f, arr, **kw):
        real(f, arr[: max(1, len(arr) // 2)], **kw)
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(T.np, "save", full_disk)
    with pytest.raises(OSError, match="No space"):
        T.save_trajectories(tmp_path / "d", traj)
    assert not [p.name for p in (tmp_path / "d").iterdir() if ".tmp" in p.name]


def _tiny_trajectories(n=2, t=3, **over):
    from unisafe_jax.data.trajectories import Trajectories

    length = np.full(n, t, np.int32)
    kw = dict(obs={"image": np.zeros((n, t, 8, 8, 3), np.uint8)}, action=np.tile(np.eye(3, dtype=np.float32)[0], (n, t, 1)),
              label=np.ones((n, t), np.int8), state=np.zeros((n, t, 3), np.float32),
              is_first=np.arange(t)[None].repeat(n, 0) == 0, is_last=np.arange(t)[None].repeat(n, 0) == t - 1,
              length=length, meta={"env": "dubins", "action_space": "discrete"})
    kw.update(over)
    return Trajectories(**kw)


def test_float_images_and_non_one_hot_discrete_actions_are_refused():
    _tiny_trajectories().validate()
    with pytest.raises(ValueError, match=r"float32 obs\['image'\] must be vectors.*float image\? images must be uint8"):
        _tiny_trajectories(obs={"image": np.full((2, 3, 8, 8, 3), 0.5, np.float32)}).validate()
    with pytest.raises(ValueError, match=r"one-hot \(N, T, num_actions >= 2\), got \(2, 3, 1\)"):
        _tiny_trajectories(action=np.zeros((2, 3, 1), np.float32)).validate()
    with pytest.raises(ValueError, match=r"one-hot on valid steps; 6 step\(s\) are not"):
        _tiny_trajectories(action=np.full((2, 3, 3), 1 / 3, np.float32)).validate()


@pytest.mark.parametrize("module, argv, message", [
    ("experiments.dubins_dataset", ["--max-len", "0"], "--max-len must be >= 2"),
    ("experiments.dubins_dataset", ["--max-len", "1"], "--max-len must be >= 2"),
    ("experiments.train_world_model", ["--data", "D", "--eval-fraction", "1.5"], r"--eval-fraction must lie in \(0, 1\)"),
    ("experiments.train_world_model", ["--data", "D", "--horizon", "0"], "--horizon must be >= 1"),
    ("experiments.train_world_model", ["--data", "D", "--max-eval", "0"], "--max-eval must be >= 1"),
    ("benchmarks.suite", ["--budget-s", "-1"], "--budget-s must be > 0"),
])
def test_cli_inputs_are_checked_before_any_work_or_write(tmp_path, capsys, module, argv, message):
    import importlib

    argv = [str(tmp_path / a) if a == "D" else a for a in argv]
    with pytest.raises(SystemExit):
        importlib.import_module(module).main(["--preset", "smoke", "--out", str(tmp_path / "o"), *argv])
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


def test_dataset_library_refuses_max_len_below_two():
    from unisafe_jax.data.dubins import make_dubins_dataset

    with pytest.raises(ValueError, match="max_len must be an integer >= 2"):
        make_dubins_dataset("obstacle", 2, 0, 2, image_size=8, max_len=1)
