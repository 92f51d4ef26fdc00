"""Trajectory container and its on-disk format.

A :class:`Trajectories` holds N padded trajectories of at most T steps:

    obs[key]   (N, T, ...)   observations; images uint8 (N, T, H, W, 3), vectors float32 (N, T, D)
    action     (N, T, A)     float32, the action taken *after* observing obs[:, t]
                             (discrete actions one-hot); zeros past the end
    label      (N, T)        int8, +1 safe / -1 failure (the paper's l_t); 0 past the end
    state      (N, T, S)     float32 privileged state (for evaluation only, never for training)
    is_first   (N, T)        bool, True at t = 0
    is_last    (N, T)        bool, True at t = length - 1
    length     (N,)          int32, number of valid steps (>= 1)
    meta       dict          JSON-able description (env, setting, split, action space, ...)
    reward     (N, T) | None optional float32 task reward received *after* ``action[:, t]``
                             (zeros past the end); only offline task-policy learning reads it
                             (``experiments.blocks_lompo``), the safety pipeline never does

Valid steps are ``t < length``; transitions ``(obs_t, action_t, obs_{t+1})`` are valid for
``t < length - 1``.

On disk a dataset is a directory: one ``.npy`` file per array plus ``meta.json`` (format
version, counts, shapes, dtypes, byte sizes). Every file is written to a temporary name and
renamed; ``meta.json`` is written last, so a directory without it (or with sizes that do not
match) is an interrupted or truncated write and is rejected on load with a message naming the
file. Arrays load memory-mapped, so image datasets larger than RAM are fine.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from unisafe_jax.io import _default_mode, read_json, remove_stale_temporaries, write_json

FORMAT_NAME = "unisafe_jax.trajectories"
FORMAT_VERSION = 1

_FIXED_DTYPES = {
    "action": np.float32,
    "label": np.int8,
    "state": np.float32,
    "is_first": np.bool_,
    "is_last": np.bool_,
    "length": np.int32,
}


@dataclasses.dataclass(frozen=True)
class Trajectories:
    """N padded trajectories (see the module docstring for shapes)."""

    obs: Mapping[str, np.ndarray]
    action: np.ndarray
    label: np.ndarray
    state: np.ndarray
    is_first: np.ndarray
    is_last: np.ndarray
    length: np.ndarray
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    reward: np.ndarray | None = None

    @property
    def num(self) -> int:
        return int(self.length.shape[0])

    @property
    def max_len(self) -> int:
        return int(self.action.shape[1])

    @property
    def num_steps(self) -> int:
        return int(np.sum(self.length))

    @property
    def num_transitions(self) -> int:
        return int(np.sum(np.maximum(self.length - 1, 0)))

    def valid_mask(self) -> np.ndarray:
        """(N, T) bool, True on valid steps."""
        return np.arange(self.max_len)[None, :] < np.asarray(self.length)[:, None]

    def select(self, index) -> "Trajectories":
        """Trajectories at ``index`` (an integer array or slice over N)."""
        return Trajectories(
            obs={k: np.asarray(v[index]) for k, v in self.obs.items()},
            action=np.asarray(self.action[index]), label=np.asarray(self.label[index]),
            state=np.asarray(self.state[index]), is_first=np.asarray(self.is_first[index]),
            is_last=np.asarray(self.is_last[index]), length=np.asarray(self.length[index]),
            meta=dict(self.meta), reward=None if self.reward is None else np.asarray(self.reward[index]))

    def arrays(self) -> dict[str, np.ndarray]:
        """All arrays by their on-disk names (observations as ``obs.<key>``)."""
        out = {f"obs.{k}": v for k, v in self.obs.items()}
        for name in _FIXED_DTYPES:
            out[name] = getattr(self, name)
        if self.reward is not None:
            out["reward"] = self.reward
        return out

    def validate(self, where: str = "trajectories") -> "Trajectories":
        """Check shapes, dtypes, flags and labels; raise ``ValueError`` naming the problem."""
        validate_trajectories(self, where)
        return self


def concatenate(parts: list[Trajectories], meta: Mapping[str, Any] | None = None) -> Trajectories:
    """Concatenate along N, padding T to the longest part."""
    if not parts:
        raise ValueError("concatenate needs at least one Trajectories")
    keys = set(parts[0].obs)
    for p in parts:
        if set(p.obs) != keys:
            raise ValueError(f"observation keys differ: {sorted(keys)} vs {sorted(p.obs)}")
    if len({p.reward is None for p in parts}) > 1:
        raise ValueError("concatenate: some parts have rewards and some do not")
    t_max = max(p.max_len for p in parts)

    def pad(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        if x.ndim < 2 or x.shape[1] == t_max:
            return x
        widths = [(0, 0), (0, t_max - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
        return np.pad(x, widths)

    cat = lambda name: np.concatenate([pad(getattr(p, name)) for p in parts], axis=0)
    return Trajectories(
        obs={k: np.concatenate([pad(p.obs[k]) for p in parts], axis=0) for k in sorted(keys)},
        action=cat("action"), label=cat("label"), state=cat("state"),
        is_first=cat("is_first"), is_last=cat("is_last"),
        length=np.concatenate([np.asarray(p.length) for p in parts]),
        meta=dict(meta if meta is not None else parts[0].meta),
        reward=None if parts[0].reward is None else cat("reward"))


def validate_trajectories(traj: Trajectories, where: str = "trajectories") -> None:
    """Raise ``ValueError`` (naming ``where`` and the array) on any inconsistency."""
    length = np.asarray(traj.length)
    if length.ndim != 1:
        raise ValueError(f"{where}: length must have shape (N,), got {length.shape}")
    n = length.shape[0]
    action = np.asarray(traj.action)
    if action.ndim != 3 or action.shape[0] != n:
        raise ValueError(f"{where}: action must have shape (N={n}, T, A), got {action.shape}")
    t = action.shape[1]
    for name, dtype in _FIXED_DTYPES.items():
        arr = np.asarray(getattr(traj, name))
        if arr.dtype != dtype:
            raise ValueError(f"{where}: {name} must have dtype {np.dtype(dtype).name}, got {arr.dtype}")
        if name != "length" and (arr.ndim < 2 or arr.shape[:2] != (n, t)):
            raise ValueError(f"{where}: {name} must start with shape (N={n}, T={t}), got {arr.shape}")
    if np.asarray(traj.label).ndim != 2 or np.asarray(traj.is_first).ndim != 2:
        raise ValueError(f"{where}: label, is_first and is_last must have shape (N, T)")
    if np.asarray(traj.state).ndim != 3:
        raise ValueError(f"{where}: state must have shape (N, T, S), got {np.asarray(traj.state).shape}")
    if n and (length.min() < 1 or length.max() > t):
        raise ValueError(f"{where}: lengths must lie in [1, T={t}], got [{length.min()}, {length.max()}]")
    if not traj.obs:
        raise ValueError(f"{where}: no observations")
    for k, v in traj.obs.items():
        v = np.asarray(v)
        if v.shape[:2] != (n, t):
            raise ValueError(f"{where}: obs[{k!r}] must start with shape (N={n}, T={t}), got {v.shape}")
        if v.dtype == np.uint8:
            if v.ndim != 5 or v.shape[-1] != 3:
                hint = " (channels first? images are channels last)" if v.ndim == 5 and v.shape[2] == 3 else ""
                raise ValueError(f"{where}: image obs[{k!r}] must be (N, T, H, W, 3) uint8, got {v.shape}{hint}")
        elif v.dtype == np.float32:
            if v.ndim != 3:
                hint = (" (a float image? images must be uint8 in [0, 255], channels last: "
                        "np.round(x * 255).astype(np.uint8) for one in [0, 1])" if v.ndim >= 4 else "")
                raise ValueError(f"{where}: float32 obs[{k!r}] must be vectors (N, T, D), got {v.shape}{hint}")
            if not np.isfinite(v).all():
                raise ValueError(f"{where}: obs[{k!r}] contains NaN or inf")
        else:
            raise ValueError(f"{where}: obs[{k!r}] must be uint8 images or float32 vectors, got {v.dtype}")
    if not np.isfinite(action).all():
        raise ValueError(f"{where}: action contains NaN or inf")
    if traj.meta.get("action_space") == "discrete" and n:   # one-hot vectors of the chosen index on valid steps
        valid_steps = action[np.arange(t)[None, :] < length[:, None]]
        if action.shape[-1] < 2:
            raise ValueError(f"{where}: a discrete dataset's actions must be one-hot (N, T, num_actions >= 2), "
                             f"got {action.shape} (indices? use np.eye(num_actions)[index])")
        if not (np.isin(valid_steps, (0.0, 1.0)).all() and (valid_steps.sum(-1) == 1).all()):
            bad = int(np.sum(~(np.isin(valid_steps, (0.0, 1.0)).all(-1) & (valid_steps.sum(-1) == 1))))
            raise ValueError(f"{where}: a discrete dataset's actions must be one-hot on valid steps; {bad} step(s) "
                             "are not (soft scores or several actions?)")
    if not np.isfinite(np.asarray(traj.state)).all():
        raise ValueError(f"{where}: state contains NaN or inf")
    if traj.reward is not None:
        r = np.asarray(traj.reward)
        if r.dtype != np.float32 or r.shape != (n, t):
            raise ValueError(f"{where}: reward must be float32 of shape (N={n}, T={t}), got {r.dtype} {r.shape}")
        if not np.isfinite(r).all():
            raise ValueError(f"{where}: reward contains NaN or inf")
    valid = np.arange(t)[None, :] < length[:, None]
    label = np.asarray(traj.label)
    if n and not np.isin(label[valid], (-1, 1)).all():
        raise ValueError(f"{where}: labels on valid steps must be +1 (safe) or -1 (failure)")
    first = np.asarray(traj.is_first)
    last = np.asarray(traj.is_last)
    if n and (not first[:, 0].all() or first[:, 1:].any()):
        raise ValueError(f"{where}: is_first must be True exactly at t = 0")
    if n and not np.array_equal(last, np.arange(t)[None, :] == (length[:, None] - 1)):
        raise ValueError(f"{where}: is_last must be True exactly at t = length - 1")


def _npy_payload_ok(path: Path, shape: tuple, dtype: np.dtype) -> str | None:
    """Return an error string if the .npy file at ``path`` is truncated or mismatched."""
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        return f"cannot read ({e}); the file may be truncated"
    if tuple(arr.shape) != tuple(shape):
        return f"shape {tuple(arr.shape)} does not match meta.json {tuple(shape)}"
    if arr.dtype != dtype:
        return f"dtype {arr.dtype} does not match meta.json {dtype}"
    return None


def save_trajectories(path: str | os.PathLike, traj: Trajectories) -> Path:
    """Validate and write ``traj`` to directory ``path`` (atomically per file, meta last)."""
    path = Path(path)
    traj.validate(str(path))
    path.mkdir(parents=True, exist_ok=True)
    meta_path = path / "meta.json"
    if meta_path.exists():  # invalidate the old dataset before overwriting its arrays
        os.unlink(meta_path)
    entries = {}
    for name, arr in traj.arrays().items():
        arr = np.ascontiguousarray(arr)
        remove_stale_temporaries(path, name)   # of a write killed before its rename
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp.npy", dir=path)
        final = path / f"{name}.npy"
        try:   # a failed write (a full disk) removes its temporary; the file gets the umask's mode
            _default_mode(fd)
            with os.fdopen(fd, "wb") as f:
                np.save(f, arr, allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        entries[name] = {"shape": list(arr.shape), "dtype": arr.dtype.str, "bytes": final.stat().st_size}
    write_json(meta_path, {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION,
        "num_trajectories": traj.num, "max_len": traj.max_len,
        "num_steps": traj.num_steps, "num_transitions": traj.num_transitions,
        "arrays": entries, "meta": dict(traj.meta),
    })
    return path


def load_trajectories(path: str | os.PathLike, mmap: bool = True) -> Trajectories:
    """Load and validate a dataset directory written by :func:`save_trajectories`.

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file and the problem on a missing,
    truncated, mismatched or wrong-version dataset.
    """
    path = Path(path)
    meta_path = path / "meta.json"
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no dataset directory")
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path}: missing; the dataset is incomplete (interrupted write?)")
    meta = read_json(meta_path)
    if meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{meta_path}: not a {FORMAT_NAME} dataset (format={meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{meta_path}: format version {meta.get('format_version')} is not supported "
                         f"(this code reads version {FORMAT_VERSION})")
    arrays = {}
    for name, entry in meta["arrays"].items():
        f = path / f"{name}.npy"
        if not f.exists():
            raise FileNotFoundError(f"{f}: missing array listed in meta.json")
        size = f.stat().st_size
        if size != entry["bytes"]:
            raise ValueError(f"{f}: {size} bytes on disk but meta.json says {entry['bytes']}; "
                             "the file is truncated or was replaced")
        err = _npy_payload_ok(f, tuple(entry["shape"]), np.dtype(entry["dtype"]))
        if err:
            raise ValueError(f"{f}: {err}")
        arr = np.load(f, mmap_mode="r" if mmap else None, allow_pickle=False)
        arrays[name] = arr
    missing = [n for n in _FIXED_DTYPES if n not in arrays]
    if missing:
        raise ValueError(f"{meta_path}: arrays {missing} are missing")
    obs = {name[4:]: arr for name, arr in arrays.items() if name.startswith("obs.")}
    traj = Trajectories(obs=obs, meta=meta.get("meta", {}), reward=arrays.get("reward"),
                        **{n: arrays[n] for n in _FIXED_DTYPES})
    if traj.num != meta["num_trajectories"]:
        raise ValueError(f"{meta_path}: {traj.num} trajectories on disk, meta.json says "
                         f"{meta['num_trajectories']}")
    traj.validate(str(path))
    return traj
