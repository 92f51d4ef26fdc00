"""Checkpoints that do not fit: another configuration's, or a truncated one, are refused with an error
that names the file (orbax alone restores another configuration's parameters into the requested
shapes without a word, and a truncated npz surfaces as ``BadZipFile``)."""

import json
import shutil

import jax
import numpy as np
import pytest

import unisafe_jax.world_model as wm
from tests.world_model.synthetic import moving_dot
from unisafe_jax.uncertainty import EnsembleConfig, init_ensemble, load_ensemble, save_ensemble, train_ensemble
from unisafe_jax.uncertainty.flows import FlowConfig, init_flow, load_flow, save_flow


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_world_model_of_another_config_or_truncated_is_refused(tmp_path):
    traj = moving_dot(4, t=8)
    cfg = wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(traj), 2, cnn_depth=4)
    good = tmp_path / "good"
    wm.WorldModel(cfg, wm.init_world_model(cfg, jax.random.PRNGKey(0))).save(good)
    assert wm.WorldModel.load(good).config == cfg

    other = tmp_path / "other"
    shutil.copytree(good, other)
    c = json.loads((other / "config.json").read_text())
    c["deter"] = 2 * c["deter"]
    (other / "config.json").write_text(json.dumps(c))
    with pytest.raises(ValueError, match=r"another configuration: .*saved \(\d+, \d+\) float32, this config needs"):
        wm.WorldModel.load(other)

    files = [p for p in (good / "params").rglob("*") if p.is_file()]
    _truncate(max(files, key=lambda p: p.stat().st_size))
    with pytest.raises(ValueError, match=r"(?s)params: .*truncated or corrupted"):
        wm.WorldModel.load(good)


@pytest.mark.parametrize("kind", ["ensemble", "flow"])
def test_ensemble_and_flow_files_of_another_config_or_truncated_are_refused(tmp_path, kind):
    if kind == "ensemble":
        cfg = EnsembleConfig(num_members=3, d_in=4, d_out=2)
        save, load, cfg_file, params_file = save_ensemble, load_ensemble, "ensemble_config.json", "ensemble_params.npz"
        save(tmp_path / "a", init_ensemble(cfg, jax.random.PRNGKey(0)), cfg)
        field = "d_in"
    else:
        cfg = FlowConfig(dim=3, num_layers=2, hidden=8)
        save, load, cfg_file, params_file = save_flow, load_flow, "flow_config.json", "flow_params.npz"
        save(tmp_path / "a", init_flow(cfg, jax.random.PRNGKey(0)), cfg)
        field = "hidden"
    params, loaded = load(tmp_path / "a")
    assert loaded == cfg

    shutil.copytree(tmp_path / "a", tmp_path / "b")
    c = json.loads((tmp_path / "b" / cfg_file).read_text())
    c[field] += 1
    (tmp_path / "b" / cfg_file).write_text(json.dumps(c))
    with pytest.raises(ValueError, match=f"{params_file}: the checkpoint was written for another configuration"):
        load(tmp_path / "b")

    _truncate(tmp_path / "a" / params_file)
    with pytest.raises(ValueError, match=f"{params_file}: not a readable .npz .*truncated or corrupted"):
        load(tmp_path / "a")


def test_training_directory_of_another_config_is_refused_and_left_intact(tmp_path):
    x = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
    y = 2 * x[:, :2]
    base = EnsembleConfig(num_members=2, d_in=3, d_out=2, hidden_mults=(4, 4), batch_size=32, num_steps=10,
                          chunk_steps=5)
    train_ensemble(base, jax.random.PRNGKey(0), x, y, out_dir=tmp_path / "run", progress=False)
    before = sorted((p.relative_to(tmp_path), p.stat().st_size) for p in (tmp_path / "run").rglob("*") if p.is_file())
    wider = EnsembleConfig(num_members=2, d_in=3, d_out=2, hidden_mults=(8, 8), batch_size=32, num_steps=20,
                           chunk_steps=5)
    with pytest.raises(ValueError, match=r"checkpoints/10: the checkpoint was written for another configuration"):
        train_ensemble(wider, jax.random.PRNGKey(0), x, y, out_dir=tmp_path / "run", progress=False)
    after = sorted((p.relative_to(tmp_path), p.stat().st_size) for p in (tmp_path / "run").rglob("*") if p.is_file())
    assert after == before  # nothing on disk was touched

    ckpt_files = [p for p in (tmp_path / "run" / "checkpoints" / "10").rglob("*") if p.is_file()]
    _truncate(max(ckpt_files, key=lambda p: p.stat().st_size))
    with pytest.raises(ValueError, match=r"(?s)checkpoints/10: .*truncated or corrupted"):
        train_ensemble(base, jax.random.PRNGKey(0), x, y, out_dir=tmp_path / "run", progress=False)
