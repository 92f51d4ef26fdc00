"""Orbax checkpoints of the training state, and loading a trained world model.

Layout of a training directory ``out_dir``::

    config.json          world-model config (written once)
    train_config.json    training config
    checkpoints/<step>/  orbax: {params, opt_state, step, key}
    metrics.jsonl        one line per logged chunk
"""

from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp

from unisafe_jax.checkpoints import checkpoint_manager as _shared_manager
from unisafe_jax.checkpoints import restore_state, save_state  # noqa: F401  (re-exported)
from unisafe_jax.config_io import config_from_dict as _from_dict
from unisafe_jax.io import read_json, write_json
from unisafe_jax.world_model.config import (TrainConfig, WorldModelConfig, config_from_dict,
                                            config_to_dict)
from unisafe_jax.world_model.train_state import init_train_state


def checkpoint_manager(out_dir, keep: int = 2) -> ocp.CheckpointManager:
    """Manager of ``out_dir/checkpoints``."""
    return _shared_manager(Path(out_dir) / "checkpoints", keep)


def write_configs(out_dir, config: WorldModelConfig, train_config: TrainConfig) -> None:
    out_dir = Path(out_dir)
    cfg = config_to_dict(config)
    path = out_dir / "config.json"
    if path.exists() and read_json(path) != cfg:
        raise ValueError(f"{path}: a run with a different world-model config exists in {out_dir}; "
                         "use a fresh --out directory")
    write_json(path, cfg)
    write_json(out_dir / "train_config.json", train_config)


def load_world_model(out_dir, step: int | None = None):
    """``(params, config)`` of the latest (or given) checkpoint of a training run in ``out_dir``
    (the project's order: parameters first, as every apply function takes them)."""
    out_dir = Path(out_dir)
    if not (out_dir / "config.json").exists():
        raise FileNotFoundError(f"{out_dir / 'config.json'}: missing; not a world-model training directory")
    config = config_from_dict(read_json(out_dir / "config.json"))
    train_config = _from_dict(TrainConfig, read_json(out_dir / "train_config.json"), source=out_dir / "train_config.json")
    target = jax.eval_shape(lambda k: init_train_state(config, train_config, k), jax.random.PRNGKey(0))
    manager = checkpoint_manager(out_dir)
    state = restore_state(manager, target, step)
    manager.close()
    if state is None:
        raise FileNotFoundError(f"{out_dir / 'checkpoints'}: no checkpoint saved yet")
    return state["params"], config
