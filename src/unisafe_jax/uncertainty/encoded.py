"""Encoded splits: the frozen world model's posterior latents of a dataset split, and scoring them.

:class:`EncodedSplit` holds one split's latents beside its actions, lengths and privileged state;
:func:`encode_split` / :func:`encode_dataset` make them, :func:`save_encoded` / :func:`load_encoded`
keep them in one npz, :func:`score_split` scores every transition with an uncertainty function and
:func:`band_transitions` marks the Dubins OOD-only evaluation's transitions into the bands. The
uncertainty stage (:mod:`unisafe_jax.uncertainty.api`) trains, calibrates and evaluates on them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np


@dataclasses.dataclass(frozen=True)
class EncodedSplit:
    """Posterior latents of one split: feat (N, T, F), deter (N, T, D), action (N, T, A), length (N,),
    state (N, T, P) (privileged, for evaluation only), env (dataset name)."""

    feat: np.ndarray
    deter: np.ndarray
    action: np.ndarray
    length: np.ndarray
    state: np.ndarray
    env: str = ""

    @property
    def num(self) -> int:
        return int(self.feat.shape[0])


def encode_split(world_model, traj, key=None, sample: bool = False, batch_size: int = 32) -> EncodedSplit:
    """Encode a :class:`~unisafe_jax.data.trajectories.Trajectories` with a world model (``sample``:
    posterior samples instead of means)."""
    from unisafe_jax.world_model import encode_trajectories

    key = jax.random.PRNGKey(0) if key is None else key
    lat = encode_trajectories(world_model.params, world_model.config, traj, batch_size, key, sample=sample)
    return EncodedSplit(feat=lat["feat"], deter=lat["deter"], action=np.asarray(traj.action),
                        length=np.asarray(traj.length), state=np.asarray(traj.state),
                        env=str(traj.meta.get("env", "")))


SPLITS = ("train", "calibration", "id_eval", "ood_eval")


def encode_dataset(world_model, data_dir, key, config: "UncertaintyConfig") -> dict[str, EncodedSplit]:
    """Encode the splits of a dataset directory (``train/`` and ``calibration/`` required,
    ``id_eval/`` and ``ood_eval/`` optional): posterior means, the train split sampled when
    ``config.sample_posterior`` (``config``: :class:`unisafe_jax.uncertainty.api.UncertaintyConfig`)."""
    from unisafe_jax.data.trajectories import load_trajectories

    out = {}
    for i, split in enumerate(SPLITS):
        d = Path(data_dir) / split
        if not d.is_dir():
            if split in ("train", "calibration"):
                raise FileNotFoundError(f"{d}: missing split (need train/ and calibration/)")
            continue
        out[split] = encode_split(world_model, load_trajectories(d), jax.random.fold_in(key, i),
                                  config.sample_posterior and split == "train", config.encode_batch)
    return out


def save_encoded(path, splits: dict[str, EncodedSplit]) -> Path:
    """One npz (atomic) of encoded splits, ``split/field`` keys."""
    from unisafe_jax.io import atomic_save_npz

    arrays = {}
    for name, sp in splits.items():
        for f in dataclasses.fields(EncodedSplit):
            arrays[f"{name}/{f.name}"] = np.asarray(getattr(sp, f.name))
    return atomic_save_npz(path, **arrays)


def load_encoded(path) -> dict[str, EncodedSplit]:
    """What :func:`save_encoded` wrote (``train`` and ``calibration`` required)."""
    raw: dict = {}
    with np.load(path, allow_pickle=False) as f:
        for name in f.files:
            split, key = name.split("/", 1)
            raw.setdefault(split, {})[key] = f[name]
    for split in ("train", "calibration"):
        if split not in raw:
            raise ValueError(f"{path}: no {split!r} latents")
    return {k: EncodedSplit(feat=v["feat"], deter=v["deter"], action=v["action"], length=v["length"],
                            state=v["state"], env=str(v.get("env", ""))) for k, v in raw.items()}


def _as_split(x, world_model, key, sample: bool, batch_size: int) -> EncodedSplit | None:
    if x is None or isinstance(x, EncodedSplit):
        return x
    if world_model is None:
        raise ValueError("trajectories given without a world model to encode them")
    return encode_split(world_model, x, key, sample, batch_size)


def score_split(fn, lat: EncodedSplit, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-transition scores (N, T-1) (NaN past the end) and transition counts (N,)."""
    from unisafe_jax.uncertainty.latents import transition_pairs

    inputs, _, mask = transition_pairs(lat.feat, lat.deter, lat.action, lat.length)
    f = lat.feat.shape[-1]
    flat = inputs.reshape(-1, inputs.shape[-1])
    scores = np.empty(flat.shape[0], np.float32)
    for s in range(0, flat.shape[0], batch):
        chunk = flat[s:s + batch]
        scores[s:s + len(chunk)] = np.asarray(fn(chunk[:, :f], chunk[:, f:]))
    scores = scores.reshape(mask.shape)
    scores[~mask] = np.nan
    return scores, mask.sum(1)


def band_transitions(lat: EncodedSplit, band_y: float) -> tuple[np.ndarray, np.ndarray]:
    """Dubins OOD-only evaluation: (entering (N, T-1), in_band (N, T-1)) masks of transitions into
    / inside the bands |y| > band_y, from the privileged state."""
    y = np.abs(lat.state[..., 1])
    valid = np.arange(y.shape[1] - 1)[None, :] < (lat.length[:, None] - 1)
    in_band = (y[:, 1:] > band_y) & valid
    entering = in_band & (y[:, :-1] <= band_y)
    return entering, in_band


__all__ = ["EncodedSplit", "encode_split", "SPLITS", "encode_dataset", "save_encoded", "load_encoded", "score_split",
           "band_transitions"]
