"""Orbax checkpoints of training-state pytrees, shared by every trainer (world model, ensemble,
flows, DDQN, SAC). Synchronous saves: a checkpoint on disk is complete when ``save_state`` returns."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


def checkpoint_manager(ckpt_dir, keep: int = 2) -> ocp.CheckpointManager:
    """Manager of ``ckpt_dir/<step>/`` keeping the newest ``keep`` checkpoints."""
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False,
                                        cleanup_tmp_directories=True)   # what a killed save left behind
    # the handler named up front, so a fresh process can read a checkpoint's metadata (shapes) before restoring
    return ocp.CheckpointManager(Path(ckpt_dir).absolute(), options=opts, item_handlers=ocp.StandardCheckpointHandler())


def save_state(manager: ocp.CheckpointManager, step: int, state: Any) -> None:
    manager.save(int(step), args=ocp.args.StandardSave(state), force=True)
    manager.wait_until_finished()


def _path_name(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return "/".join(parts)


def _dtype_name(dtype) -> str:
    try:
        return np.dtype(dtype).name
    except TypeError:          # extended dtypes (typed PRNG keys)
        return str(dtype)


def _signature(tree) -> dict[str, tuple]:
    """{path: (shape, dtype)} of the array-like leaves (leaves without a shape, e.g. Python scalars, are
    not compared)."""
    leaves = jax.tree_util.tree_leaves_with_path(tree, is_leaf=lambda x: hasattr(x, "shape") and hasattr(x, "dtype"))
    return {_path_name(p): (tuple(int(d) for d in x.shape), _dtype_name(x.dtype)) for p, x in leaves
            if hasattr(x, "shape") and hasattr(x, "dtype")}


def _placed(abstract: Any) -> Any:
    """``abstract`` with a sharding on every leaf that has none: replicated over the mesh of
    ``unisafe_jax.sharding.data_parallel`` when one is set, else the default device. (Without one,
    orbax puts each array back where it was when saved -- another device, or a mesh that this
    process does not have.)"""
    from jax.sharding import NamedSharding, PartitionSpec, SingleDeviceSharding

    mesh = jax.sharding.get_mesh() if not jax.sharding.get_abstract_mesh().empty else None
    default = NamedSharding(mesh, PartitionSpec()) if mesh is not None and not mesh.empty else \
        SingleDeviceSharding(jax.devices()[0])

    def one(x):
        if isinstance(x, jax.ShapeDtypeStruct) and x.sharding is None:
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=default)
        return x

    return jax.tree_util.tree_map(one, abstract)


def shape_mismatches(saved: Any, expected: Any) -> list[str]:
    """Leaves whose path, shape or dtype differ between two trees of arrays / ShapeDtypeStructs /
    orbax array metadata (paths compared by their key names, so a dict and a dataclass with the same
    fields agree). Empty when the trees match."""
    a, b = _signature(saved), _signature(expected)
    out = []
    for k in sorted(set(a) | set(b)):
        if k not in a:
            out.append(f"{k}: missing from the checkpoint")
        elif k not in b:
            out.append(f"{k}: in the checkpoint but not in this model")
        elif a[k] != b[k]:
            out.append(f"{k}: saved {a[k][0]} {a[k][1]}, this config needs {b[k][0]} {b[k][1]}")
    return out


def check_shapes(saved: Any, expected: Any, where) -> None:
    """``ValueError`` naming ``where`` and the first mismatching leaves when ``saved`` (what is on
    disk) does not have the shapes of ``expected`` (what the configuration builds): a checkpoint of
    another configuration. Orbax would otherwise restore it into the requested shapes silently."""
    bad = shape_mismatches(saved, expected)
    if bad:
        more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
        raise ValueError(f"{where}: the checkpoint was written for another configuration: "
                         + "; ".join(bad[:5]) + more)


def restore_state(manager: ocp.CheckpointManager, target: Any, step: int | None = None) -> Any | None:
    """Restore into the structure of ``target`` (arrays or ShapeDtypeStructs; the latest step by
    default); None if nothing was saved. ``ValueError`` for a checkpoint of other shapes (another
    configuration) or one that cannot be read (truncated, corrupted)."""
    step = manager.latest_step() if step is None else step
    if step is None:
        return None
    abstract = _placed(jax.tree_util.tree_map(
        lambda x: x if isinstance(x, jax.ShapeDtypeStruct) else ocp.utils.to_shape_dtype_struct(x), target))
    where = Path(str(manager.directory)) / str(step)
    try:
        saved = manager.item_metadata(step)
    except Exception as e:  # noqa: BLE001 -- orbax raises many types for unreadable metadata
        raise ValueError(f"{where}: cannot read the checkpoint's metadata ({type(e).__name__}: {e}); "
                         "it is truncated or corrupted") from e
    if saved is not None:
        check_shapes(saved, abstract, where)
    try:
        return manager.restore(step, args=ocp.args.StandardRestore(abstract))
    except Exception as e:  # noqa: BLE001 -- orbax / TensorStore raise several types for an unreadable file
        raise ValueError(f"{where}: the checkpoint cannot be read ({e}); is it truncated or corrupted?") from e


def restore_params(directory, abstract: Any) -> Any:
    """Parameters saved by ``ocp.StandardCheckpointer`` in ``directory``, checked against the shapes
    of ``abstract`` (what the configuration builds) before restoring: ``ValueError`` for another
    configuration's or an unreadable (truncated, corrupted) checkpoint."""
    directory = Path(directory)
    with ocp.StandardCheckpointer() as ckptr:
        try:
            md = ckptr.metadata(directory)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{directory}: cannot read the checkpoint's metadata ({type(e).__name__}: {e}); "
                             "it is truncated or corrupted") from e
        check_shapes(getattr(md, "item_metadata", md), abstract, directory)
        try:
            return ckptr.restore(directory, _placed(abstract))
        except Exception as e:  # noqa: BLE001 -- orbax / TensorStore raise several types for an unreadable file
            raise ValueError(f"{directory}: the checkpoint cannot be read ({e}); is it truncated or corrupted?") from e
