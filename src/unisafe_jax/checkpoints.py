"""Orbax checkpoints of training-state pytrees, shared by every trainer (world model, ensemble,
flows, DDQN, SAC). Synchronous saves: a checkpoint on disk is complete when ``save_state`` returns."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp


def checkpoint_manager(ckpt_dir, keep: int = 2) -> ocp.CheckpointManager:
    """Manager of ``ckpt_dir/<step>/`` keeping the newest ``keep`` checkpoints."""
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(ckpt_dir).absolute(), options=opts)


def save_state(manager: ocp.CheckpointManager, step: int, state: Any) -> None:
    manager.save(int(step), args=ocp.args.StandardSave(state), force=True)
    manager.wait_until_finished()


def restore_state(manager: ocp.CheckpointManager, target: Any, step: int | None = None) -> Any | None:
    """Restore into the structure of ``target`` (arrays or ShapeDtypeStructs; the latest step by
    default); None if nothing was saved."""
    step = manager.latest_step() if step is None else step
    if step is None:
        return None
    abstract = jax.tree_util.tree_map(
        lambda x: x if isinstance(x, jax.ShapeDtypeStruct) else ocp.utils.to_shape_dtype_struct(x), target)
    return manager.restore(step, args=ocp.args.StandardRestore(abstract))
