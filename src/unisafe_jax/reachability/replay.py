"""A pure, fixed-capacity replay buffer (ring buffer over any pytree of arrays).

Our own rather than flashbax: flashbax is not installed in the project's environment, and uniform
sampling from a ring buffer is ~40 lines of pure JAX that jit, scan and vmap without surprises.

State layout: every leaf of ``data`` has shape ``(capacity, ...)``; ``pos`` is the next write
index, ``size`` the number of valid rows (saturates at capacity). ``add`` writes a batch with
wraparound (oldest rows are overwritten first); ``sample`` draws uniformly with replacement from
the valid rows.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayState:
    data: Any            # pytree, leaves (capacity, ...)
    pos: jax.Array       # () int32, next write index
    size: jax.Array      # () int32, number of valid rows

    @property
    def capacity(self) -> int:
        return jax.tree_util.tree_leaves(self.data)[0].shape[0]


def replay_init(example: Any, capacity: int) -> ReplayState:
    """Empty buffer whose rows look like ``example`` (a pytree of arrays WITHOUT the batch axis)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return ReplayState(data=data, pos=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def replay_add(state: ReplayState, batch: Any) -> ReplayState:
    """Append a batch (leaves (n, ...), same structure as the buffer rows) with wraparound.

    ``n`` may exceed the capacity: then only the last ``capacity`` rows survive (as if added one
    by one).
    """
    cap = state.capacity
    leaves = jax.tree_util.tree_leaves(batch)
    n = leaves[0].shape[0]
    for leaf, buf in zip(leaves, jax.tree_util.tree_leaves(state.data)):
        if leaf.shape[0] != n or leaf.shape[1:] != buf.shape[1:]:
            raise ValueError(f"replay_add: batch leaf {leaf.shape} does not match buffer rows {buf.shape[1:]} "
                             f"with batch size {n}")
    if n > cap:  # keep the newest `cap` rows, and advance pos as if all n were written
        batch = jax.tree_util.tree_map(lambda x: x[n - cap:], batch)
        start = (state.pos + (n - cap)) % cap
        m = cap
    else:
        start, m = state.pos, n
    idx = (start + jnp.arange(m, dtype=jnp.int32)) % cap
    data = jax.tree_util.tree_map(lambda buf, x: buf.at[idx].set(x.astype(buf.dtype)), state.data, batch)
    return ReplayState(data=data, pos=((state.pos + n) % cap).astype(jnp.int32),
                       size=jnp.minimum(state.size + n, cap).astype(jnp.int32))


def replay_sample(state: ReplayState, key: jax.Array, batch_size: int) -> Any:
    """Uniform sample (with replacement) of ``batch_size`` valid rows. An empty buffer returns row 0."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree_util.tree_map(lambda buf: buf[idx], state.data)


def dataset_sample(dataset: Any, key, batch_size: int) -> Any:
    """A uniform batch (with replacement) from a fixed transition set (leaves (N, ...))."""
    n = jax.tree_util.tree_leaves(dataset)[0].shape[0]
    idx = jax.random.randint(key, (batch_size,), 0, n)
    return jax.tree_util.tree_map(lambda x: x[idx], dataset)


def make_batch_fn(config, dataset: Any | None):
    """``(replay, key) -> (batch, n_real)`` for the config's conservative mode: the imagined replay
    (none), the dataset (cql), or ``n_real`` dataset rows followed by imagined rows (combo)."""
    mode = getattr(config, "conservative", "none")
    b = config.batch_size
    if mode != "none" and dataset is None:
        raise ValueError(f"conservative={mode!r} needs a dataset of real transitions (dataset=...)")
    if mode == "cql":
        return lambda replay, k: (dataset_sample(dataset, k, b), None)
    if mode == "combo":
        from unisafe_jax.reachability.conservative import split_batch

        n_real, n_img = split_batch(b, config.combo_real_ratio)

        def combo(replay, k):
            kr, ki = jax.random.split(k)
            real, img = dataset_sample(dataset, kr, n_real), replay_sample(replay, ki, n_img)
            return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y.astype(x.dtype)], 0), real, img), n_real
        return combo
    return lambda replay, k: (replay_sample(replay, k, b), None)


__all__ = ["ReplayState", "replay_init", "replay_add", "replay_sample", "dataset_sample", "make_batch_fn"]
