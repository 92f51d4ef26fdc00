"""Killed runs: world-model training SIGKILLed at random points, several times, then resumed, ends
with exactly the parameters of an uninterrupted run; nothing half-written is left behind.

The trainer runs in a child process (``python -c``) so it can be killed for real, mid-chunk or
mid-checkpoint. The reference is an uninterrupted child run of the same seed (same process setup).
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

CHILD = r"""
import sys, numpy as np, jax
import unisafe_jax.world_model as wm
from tests.world_model.synthetic import moving_dot
out, result = sys.argv[1], sys.argv[2]
traj = moving_dot(32, t=16, seed=0)
cfg = wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(traj), 2, cnn_depth=8)
tc = wm.train_preset("smoke", steps=200, batch_size=8, seq_len=8, chunk=5, lr=3e-3, checkpoint_every=5)
params, metrics = wm.train_world_model(cfg, tc, jax.random.PRNGKey(7), traj, out_dir=out, progress=False)
leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]
np.savez(result, *leaves, resumed_from=metrics["resumed_from"])
"""


def _start(out: Path, result: Path) -> subprocess.Popen:
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root / 'src'}{os.pathsep}{root}", "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-c", CHILD, str(out), str(result)], cwd=root, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _finish(proc: subprocess.Popen, timeout: float = 300) -> None:
    _, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err.decode()[-3000:]


def _checkpoints(run: Path) -> set:
    d = run / "checkpoints"
    return {q.name for q in d.iterdir() if q.name.isdigit()} if d.is_dir() else set()


def _leaves(path: Path):
    with np.load(path) as z:
        return [z[f"arr_{i}"] for i in range(len(z.files) - 1)], int(z["resumed_from"])


@pytest.mark.slow
def test_world_model_training_survives_sigkill(tmp_path):
    ref_res = tmp_path / "ref.npz"
    p = _start(tmp_path / "ref", ref_res)
    _finish(p)
    ref, _ = _leaves(ref_res)

    run, res = tmp_path / "killed", tmp_path / "killed.npz"
    rng = np.random.default_rng(0)
    kills = 0
    for n_ckpt in (1, 3, 6):   # kill after the n-th checkpoint of this attempt, a random moment later
        p = _start(run, res)
        before = _checkpoints(run)
        seen = set(before)           # old checkpoints are rotated away: count every name ever seen
        deadline = time.time() + 240
        while p.poll() is None and len(seen - before) < n_ckpt and time.time() < deadline:
            seen |= _checkpoints(run)
            time.sleep(0.05)
        time.sleep(float(rng.uniform(0.0, 0.5)))    # inside a chunk or inside a checkpoint write
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            p.wait()
            kills += 1
    p = _start(run, res)
    _finish(p)
    got, resumed_from = _leaves(res)
    assert kills == 3, f"only {kills} of 3 kills landed before the child finished: lengthen the run"
    assert resumed_from > 0, "the final run did not resume from a checkpoint"
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    # nothing half-written: the metrics log parses line by line, no temporary files remain
    import json
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == sorted({r["step"] for r in rows}) and rows[-1]["step"] == 200
    leftovers = [q for q in run.rglob("*") if q.name.endswith((".tmp", ".partial")) or "tmp" in q.suffixes]
    assert not leftovers, leftovers
