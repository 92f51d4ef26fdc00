"""Data parallelism over several devices with ``jax.sharding``: one mesh axis, ``"data"``.

Every trainer and simulator of the library is written for one device; run it on several by calling
it inside :func:`data_parallel`::

    from unisafe_jax.sharding import data_parallel
    with data_parallel(4):                       # a Mesh over 4 devices, axis "data"
        params, metrics = train_world_model(config, train_config, key, trajectories)

Inside the context the jitted steps put a sharding constraint (:func:`constrain_batch`) on their
batch axis -- the sampled world-model windows, the ensemble / flow minibatch, the DDQN / SAC
imagination environments and replay minibatch, the MJX environment batch, the observation batch
being encoded -- and the training states are replicated (:func:`replicate`). XLA's SPMD partitioner
does the rest: each device computes its slice of the batch and the gradient means become
all-reduces. Nothing here schedules work by hand.

Semantics do not change with the device count: random draws are identical (``jax_threefry_partitionable``
is on by default), so a sharded run differs from a one-device run only by the reassociation of the
batch reductions (float32 rounding; the tests state their tolerances). Outside the context, or with
one device, every helper is the identity and the compiled programs are the single-device ones.

``jit`` keys its compilation cache on the mesh context, so a function traced outside the context is
retraced inside it (and vice versa). Arrays whose batch axis does not divide by the device count
are left to XLA (replicated): pick batch sizes that are multiples of the device count.

Several hosts (not tested here): start every process with ``jax.distributed.initialize()``
(coordinator address, process count and index from the flags or the cluster's environment, see JAX's
multi-process guide), then ``data_parallel()`` spans ``jax.devices()`` -- every device of every host.
Each process runs the same program and loads its own copy of the datasets. What the library brings
back to the host (``encode_trajectories`` and ``evaluate_world_model`` call ``jax.device_get`` on
batch-split results; results files, checkpoints) assumes one process: across hosts those arrays
span devices a process cannot address, so the training stages are the multi-host part today.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "data"


def make_mesh(devices: int | None = None) -> Mesh:
    """A one-axis (``"data"``) mesh over the first ``devices`` of ``jax.devices()`` (all by default)."""
    available = jax.devices()
    n = len(available) if devices is None else int(devices)
    if n < 1 or n > len(available):
        raise ValueError(f"--devices {devices}: this process sees {len(available)} device(s) "
                         f"({available[0].platform}); pick 1..{len(available)}")
    return Mesh(np.asarray(available[:n]), (AXIS,), axis_types=(AxisType.Auto,))


@contextlib.contextmanager
def data_parallel(devices: int | Mesh | None = None) -> Iterator[Mesh | None]:
    """Context in which the library's jitted stages shard their batch axis over ``devices`` (a count,
    all visible devices for None, or a ready ``Mesh`` with a ``"data"`` axis). One device: no mesh
    is set at all, so the single-device programs run unchanged. Yields the mesh (None for one device)."""
    mesh = devices if isinstance(devices, Mesh) else make_mesh(devices)
    if AXIS not in mesh.axis_names:
        raise ValueError(f"data_parallel needs a mesh with a {AXIS!r} axis, got axes {mesh.axis_names}")
    if mesh.shape[AXIS] == 1:
        yield None
        return
    with jax.set_mesh(mesh):
        yield mesh


def num_shards() -> int:
    """Devices along ``"data"`` of the mesh in context (1 outside :func:`data_parallel`). Usable both
    while tracing and on the host."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or AXIS not in mesh.axis_names:
        return 1
    return int(mesh.shape[AXIS])


def _spec(ndim: int, axis: int) -> P:
    return P(*([None] * axis + [AXIS] + [None] * (ndim - axis - 1)))


def constrain_batch(tree: Any, axis: int = 0) -> Any:
    """Inside :func:`data_parallel` (and ``jit``): constrain every array leaf of ``tree`` to be split
    along ``axis`` over the ``"data"`` devices; leaves that are scalars or whose ``axis`` does not
    divide by the device count are left alone. Outside: the identity."""
    n = num_shards()
    if n == 1:
        return tree

    def one(x):
        shape = getattr(x, "shape", ())
        if len(shape) <= axis or shape[axis] % n:
            return x
        return jax.lax.with_sharding_constraint(x, _spec(len(shape), axis))

    return jax.tree_util.tree_map(one, tree)


def per_device(fn):
    """``fn`` over arrays with a leading axis of independent problems (vmapped seeds), run with that
    axis split over the ``"data"`` devices by ``jax.shard_map``: each device computes its own group
    and nothing is communicated. (Left to the SPMD partitioner, a vmapped convolution becomes a
    grouped convolution that it all-gathers.) Outside :func:`data_parallel`: ``fn`` itself. Every
    argument and output must carry that leading axis, divisible by the device count."""
    def wrapped(*args):
        if num_shards() == 1:
            return fn(*args)
        # check_vma=False: the library's scans start from fresh (unvarying) carries; nothing here is collective
        return jax.shard_map(fn, in_specs=P(AXIS), out_specs=P(AXIS), check_vma=False)(*args)

    return wrapped


def _concrete_mesh() -> Mesh | None:
    if num_shards() == 1:
        return None
    mesh = jax.sharding.get_mesh()
    return None if mesh.empty else mesh


def replicate(tree: Any) -> Any:
    """Inside :func:`data_parallel`: a copy of ``tree`` with every array on every device of the
    mesh (training states, datasets). Outside: ``tree`` unchanged."""
    mesh = _concrete_mesh()
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, P()))


def shard_batch(tree: Any, axis: int = 0) -> Any:
    """Inside :func:`data_parallel`: ``tree``'s arrays placed split along ``axis`` over the devices
    (those whose ``axis`` does not divide by the device count are replicated). Outside: unchanged."""
    mesh = _concrete_mesh()
    if mesh is None:
        return tree
    n = mesh.shape[AXIS]

    def one(x):
        shape = np.shape(x)
        spec = P() if len(shape) <= axis or shape[axis] % n else _spec(len(shape), axis)
        return jax.device_put(x, NamedSharding(mesh, spec))

    return jax.tree_util.tree_map(one, tree)


__all__ = ["AXIS", "make_mesh", "data_parallel", "num_shards", "constrain_batch", "per_device", "replicate",
           "shard_batch"]
