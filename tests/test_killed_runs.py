"""Killed runs: training (world model, ensemble, DDQN) SIGKILLed at random points, several times,
then resumed, ends with exactly the parameters of an uninterrupted run; a dataset or results file
being written when the kill lands is either the old one, the new one, or (a dataset) refused as
incomplete -- never a mix -- and nothing half-written is left behind once a write completes.

The trainer runs in a child process (``python -c``) so it can be killed for real, mid-chunk or
mid-checkpoint. The reference is an uninterrupted child run of the same seed (same process setup).
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

SAVE = r"""
leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]
np.savez(result, *leaves, resumed_from=resumed_from)
"""
CHILDREN = {
    "world_model": r"""
import sys, numpy as np, jax
import unisafe_jax.world_model as wm
from tests.world_model.synthetic import moving_dot
out, result = sys.argv[1], sys.argv[2]
traj = moving_dot(32, t=16, seed=0)
cfg = wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(traj), 2, cnn_depth=8)
tc = wm.train_preset("smoke", steps=200, batch_size=8, seq_len=8, chunk=5, lr=3e-3, checkpoint_every=5)
params, metrics = wm.train_world_model(cfg, tc, jax.random.PRNGKey(7), traj, out_dir=out, progress=False)
resumed_from = metrics["resumed_from"]
""" + SAVE,
    "ensemble": r"""
import sys, numpy as np, jax
from unisafe_jax.uncertainty import EnsembleConfig, train_ensemble
out, result = sys.argv[1], sys.argv[2]
rng = np.random.default_rng(0)
x = rng.normal(size=(2000, 8)).astype(np.float32)
y = np.sin(x[:, :4]).astype(np.float32)
cfg = EnsembleConfig(num_members=4, d_in=8, d_out=4, hidden_mults=(8, 8), batch_size=256, num_steps=700,
                     chunk_steps=25, bootstrap=True)
params, metrics = train_ensemble(cfg, jax.random.PRNGKey(3), x, y, out_dir=out, progress=False)
resumed_from = metrics["resumed_from_step"]
""" + SAVE,
    "ddqn": r"""
import sys, dataclasses, numpy as np, jax
from unisafe_jax.reachability import ddqn, privileged
out, result = sys.argv[1], sys.argv[2]
env = privileged.dubins_env("obstacle", discrete=True, horizon=20)
cfg = dataclasses.replace(ddqn.PRESETS["smoke"], num_updates=1400, chunk_updates=50, num_envs=32, batch_size=64)
state, hist, _ = ddqn.ddqn_train(cfg, env, jax.random.PRNGKey(5), workdir=out, progress=False, ckpt_interval_s=0.0)
params, resumed_from = state.params, hist[0]["resumed_from"]
""" + SAVE,
}


def _start(code: str, *args) -> subprocess.Popen:
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root / 'src'}{os.pathsep}{root}", "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], cwd=root, env=env,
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


def _leftovers(run: Path) -> list:
    """Temporary files of our atomic writes (``.<name>.<random>.tmp[.npy|.npz]``) and orbax's
    ``<step>.orbax-checkpoint-tmp-*`` directories."""
    return [q for q in run.rglob("*") if ".tmp" in q.suffixes or q.name.endswith(".partial")
            or "orbax-checkpoint-tmp" in q.name]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["world_model", "ensemble", "ddqn"])
def test_training_survives_sigkill(tmp_path, kind):
    code = CHILDREN[kind]
    ref_res = tmp_path / "ref.npz"
    p = _start(code, tmp_path / "ref", ref_res)
    _finish(p)
    ref, _ = _leaves(ref_res)

    run, res = tmp_path / "killed", tmp_path / "killed.npz"
    rng = np.random.default_rng(0)
    kills = 0
    for n_ckpt in (1, 3, 6):   # kill after the n-th checkpoint of this attempt, a random moment later
        p = _start(code, run, res)
        before = _checkpoints(run)
        seen = set(before)           # old checkpoints are rotated away: count every name ever seen
        deadline = time.time() + 240
        while p.poll() is None and len(seen - before) < n_ckpt and time.time() < deadline:
            seen |= _checkpoints(run)
            time.sleep(0.02)
        time.sleep(float(rng.uniform(0.0, 0.3)))    # inside a chunk or inside a checkpoint write
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            p.wait()
            kills += 1
    p = _start(code, run, res)
    _finish(p)
    got, resumed_from = _leaves(res)
    assert kills == 3, f"only {kills} of 3 kills landed before the child finished: lengthen the run"
    assert resumed_from > 0, "the final run did not resume from a checkpoint"
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    # nothing half-written: the metrics log parses line by line, no temporary files remain
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == sorted({r["step"] for r in rows})
    assert not _leftovers(run), _leftovers(run)


WRITER = r"""
import sys, numpy as np
from unisafe_jax.data.trajectories import save_trajectories
from unisafe_jax.io import write_json
from tests.world_model.synthetic import moving_dot
out = sys.argv[1]
versions = [moving_dot(48, t=24, size=32, seed=s) for s in (0, 1)]
i = 0
while True:   # until killed: alternate two datasets and two results files
    save_trajectories(out + "/data", versions[i % 2])
    write_json(out + "/results.json", {"version": i % 2, "rows": list(range(20000 + i % 2))})
    if i == 0:
        open(out + "/alive", "w").close()   # writing in earnest from here on
    i += 1
"""


@pytest.mark.slow
def test_dataset_and_results_writes_survive_sigkill(tmp_path):
    from tests.world_model.synthetic import moving_dot
    from unisafe_jax.data.trajectories import load_trajectories, save_trajectories

    versions = [moving_dot(48, t=24, size=32, seed=s) for s in (0, 1)]
    rng = np.random.default_rng(1)
    outcomes = {"old or new dataset": 0, "refused as incomplete": 0}
    for _ in range(6):
        (tmp_path / "alive").unlink(missing_ok=True)
        p = _start(WRITER, tmp_path)
        deadline = time.time() + 120
        while not (tmp_path / "alive").exists() and time.time() < deadline:
            time.sleep(0.02)
        assert p.poll() is None, p.communicate()[1].decode()[-2000:]
        time.sleep(float(rng.uniform(0.0, 1.0)))     # somewhere inside the stream of writes
        p.send_signal(signal.SIGKILL)
        p.wait()
        try:
            got = load_trajectories(tmp_path / "data")
        except FileNotFoundError as e:   # killed between "meta.json removed" and "meta.json written"
            assert "interrupted write" in str(e)
            outcomes["refused as incomplete"] += 1
        else:
            match = [all(np.array_equal(np.asarray(got.obs[k]), v.obs[k]) for k in v.obs)
                     and np.array_equal(np.asarray(got.action), v.action) for v in versions]
            assert any(match), "a loadable dataset that is neither the old nor the new one"
            outcomes["old or new dataset"] += 1
        results = json.loads((tmp_path / "results.json").read_text())   # always complete
        assert results["rows"] == list(range(20000 + results["version"]))
    print("kill outcomes", outcomes)
    assert sum(outcomes.values()) == 6
    # the next complete write leaves no temporary file of the killed ones behind
    save_trajectories(tmp_path / "data", versions[0])
    from unisafe_jax.io import write_json
    write_json(tmp_path / "results.json", {"version": 0})
    assert not _leftovers(tmp_path), _leftovers(tmp_path)
