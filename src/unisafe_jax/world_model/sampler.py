"""Sequence-window sampler over a device-resident dataset (runs inside jit).

A window of length L starts at any valid step ``(i, t)`` (``t < length_i``, uniform over all valid
steps) and covers steps ``t .. t + L - 1`` of trajectory ``i``; steps past the episode end are
padding with ``mask = 0``. ``is_first`` is True at the window's first step (the RSSM starts each
window from the zero state, as Dreamer does) and never inside it, since a window never crosses
into another episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.world_model.config import WorldModelConfig


def check_dataset(config: WorldModelConfig, traj: Trajectories, where: str = "dataset") -> None:
    """Validate ``traj`` (shapes, dtypes, NaN / inf, labels) and that it matches ``config.obs_spec``
    and ``config.action_dim``; raise ``ValueError`` naming the problem."""
    if traj.num == 0:
        raise ValueError(f"{where}: no trajectories (an empty split?)")
    traj.validate(where)
    for k, shape, dtype in config.obs_spec:
        if k not in traj.obs:
            raise ValueError(f"{where}: observation {k!r} required by the world model is missing "
                             f"(dataset has {sorted(traj.obs)})")
        v = traj.obs[k]
        if tuple(v.shape[2:]) != tuple(shape) or np.dtype(v.dtype).name != dtype:
            got = tuple(v.shape[2:])
            hint = (" (channels first? images are (H, W, C), channels last)"
                    if len(shape) == 3 and len(got) == 3 and got == (shape[2], shape[0], shape[1]) else "")
            raise ValueError(f"{where}: obs[{k!r}] has per-step shape {got} {v.dtype}, "
                             f"the world model expects {tuple(shape)} {dtype}{hint}")
    if traj.action.shape[-1] != config.action_dim:
        raise ValueError(f"{where}: action dim {traj.action.shape[-1]} != config.action_dim {config.action_dim}")


def failure_targets(config: WorldModelConfig, traj: Trajectories) -> np.ndarray:
    """The failure head's training labels (N, T) int8 (+1 safe / -1 failure, 0 padding): the recorded
    labels, with ``config.failure_lead = k > 0`` also -1 on every valid step that has a failure label
    within its next k steps of the same trajectory (the authors label the 3 steps before a failure)."""
    label = np.asarray(traj.label)
    k = int(config.failure_lead)
    if k == 0:
        return label
    valid = traj.valid_mask()
    bad = (label < 0) & valid
    ahead = bad.copy()
    for j in range(1, k + 1):               # failure at t + j  ->  target failure at t
        ahead[:, :-j] |= bad[:, j:]
    return np.where(valid, np.where(ahead, -1, label), label).astype(label.dtype)


def device_dataset(config: WorldModelConfig, traj: Trajectories) -> dict:
    """The arrays the sampler needs, as device arrays (images stay uint8; labels :func:`failure_targets`)."""
    check_dataset(config, traj)
    return {
        "obs": {k: jnp.asarray(np.asarray(traj.obs[k])) for k in (k for k, _, _ in config.obs_spec)},
        "action": jnp.asarray(np.asarray(traj.action)),
        "label": jnp.asarray(failure_targets(config, traj)),
        "length": jnp.asarray(np.asarray(traj.length)),
    }


def valid_starts(length, pad_to: int | None = None) -> jnp.ndarray:
    """(M, 2) int32 (trajectory, step) of every valid step; ``pad_to``: (pad_to, 2), the rows after
    M repeating the first (to stack seeds; sample only the first M, see :func:`sample_windows`)."""
    length = np.asarray(length)
    i, t = np.nonzero(np.arange(int(length.max()))[None, :] < length[:, None])
    s = np.stack([i, t], -1).astype(np.int32)
    if pad_to is not None:
        if pad_to < len(s):
            raise ValueError(f"valid_starts: pad_to {pad_to} < {len(s)} valid steps")
        s = np.concatenate([s, np.repeat(s[:1], pad_to - len(s), 0)])
    return jnp.asarray(s)


def sample_windows(data: dict, starts, key, batch_size: int, seq_len: int) -> dict:
    """A batch dict: obs (B, L, ...), action (B, L, A), label (B, L), is_first (B, L), mask (B, L).

    Windows start at a uniform row of ``starts`` (M, 2); with ``data["num_starts"]`` (a traced
    count: seeds of different datasets stacked on one padded ``starts``) only the first that many."""
    hi = data["num_starts"] if "num_starts" in data else starts.shape[0]
    pick = jax.random.randint(key, (batch_size,), 0, hi)
    i, t0 = starts[pick, 0], starts[pick, 1]
    t = t0[:, None] + jnp.arange(seq_len)[None, :]
    t_max = data["action"].shape[1] - 1
    tc = jnp.minimum(t, t_max)
    ii = i[:, None]
    mask = t < data["length"][i][:, None]
    return {
        "obs": {k: v[ii, tc] for k, v in data["obs"].items()},
        "action": jnp.where(mask[..., None], data["action"][ii, tc], 0.0),
        "label": jnp.where(mask, data["label"][ii, tc], 0).astype(jnp.int32),
        "is_first": jnp.broadcast_to(jnp.arange(seq_len)[None, :] == 0, (batch_size, seq_len)),
        "mask": mask.astype(jnp.float32),
    }
