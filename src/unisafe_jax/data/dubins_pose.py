"""State observations of Dubins trajectories: the state-observation control of issue 29.

:func:`pose_observations` replaces a dataset's images by a vector built from its privileged state
``(x, y, theta)``, so the same RSSM, loss and budget can be trained on what the image would show if
perception were solved -- and on controlled degradations of it, to measure what the dynamics need
from perception:

* ``heading_noise`` (degrees): the heading is observed with i.i.d. ``N(0, sigma)`` noise per step
  (the arrow is still drawn at the true pose; only the observation of it is noisy);
* ``position_noise`` (metres): the same for ``x`` and ``y``;
* ``heading=False``: ``(x, y)`` only -- the heading must be inferred from the motion, as from an image
  whose car is a blob.

The vector is ``(x, y, cos theta_obs, sin theta_obs)`` (or ``(x, y)``) under the key
:data:`POSE_KEY` (``"pose"``, also read by :mod:`unisafe_jax.evaluation.dubins_imagination`), zero past each trajectory's
length; the probes of :mod:`unisafe_jax.evaluation.dubins_imagination` read the car's position from
its first two entries. The noise is drawn from ``seed`` (numpy), so a control reproduces.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from unisafe_jax.data.trajectories import Trajectories

POSE_KEY = "pose"


def pose_target(state, where: str = "pose_target") -> np.ndarray:
    """The pose a probe regresses on: Dubins states (..., 3) = (x, y, theta) -> (..., 4) float64
    ``(x, y, cos theta, sin theta)``."""
    st = np.asarray(state, np.float64)
    if st.ndim < 1 or st.shape[-1] != 3:
        raise ValueError(f"{where}: needs a Dubins state (..., 3) = (x, y, theta), got {st.shape}")
    return np.concatenate([st[..., :2], np.cos(st[..., 2:3]), np.sin(st[..., 2:3])], -1)


def pose_observations(traj: Trajectories, *, heading_noise: float = 0.0, position_noise: float = 0.0,
                      heading: bool = True, seed: int = 0) -> Trajectories:
    """``traj`` with ``obs = {"pose": (N, T, 4) or (N, T, 2) float32}`` from ``traj.state`` (N, T, 3).

    ``heading_noise`` in degrees, ``position_noise`` in metres (standard deviations, >= 0)."""
    st = np.asarray(traj.state, np.float32)
    if st.ndim != 3 or st.shape[-1] != 3:
        raise ValueError(f"pose_observations: needs a Dubins state (N, T, 3) = (x, y, theta), got {st.shape}")
    for name, v in (("heading_noise", heading_noise), ("position_noise", position_noise)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"pose_observations: {name} must be a finite number >= 0, got {v!r}")
    if heading_noise and not heading:
        raise ValueError("pose_observations: heading_noise needs heading=True (the heading is not observed)")
    rng = np.random.default_rng(seed)
    xy = st[..., :2] + position_noise * rng.standard_normal(st[..., :2].shape) if position_noise else st[..., :2]
    parts = [xy]
    if heading:
        th = st[..., 2] + np.deg2rad(heading_noise) * rng.standard_normal(st[..., 2].shape) if heading_noise \
            else st[..., 2]
        parts += [np.cos(th)[..., None], np.sin(th)[..., None]]
    vec = np.where(traj.valid_mask()[..., None], np.concatenate(parts, -1), 0.0).astype(np.float32)
    meta = dict(traj.meta, observation={"kind": "pose" if heading else "xy", "heading_noise_deg": float(heading_noise),
                                        "position_noise_m": float(position_noise), "seed": int(seed)})
    return dataclasses.replace(traj, obs={POSE_KEY: vec}, meta=meta)


__all__ = ["pose_observations", "pose_target", "POSE_KEY"]
