"""Tiny synthetic dataset for world-model tests: a bright dot whose position follows the action.

pos_{t+1} = clip(pos_t + 0.12 * a_t, 0, 1), a_t ~ U[-1, 1]^2; image = Gaussian blob at pos
(size x size RGB); label -1 (failure) where pos_x < 0.2 (the left strip), else +1.
"""

from __future__ import annotations

import numpy as np

from unisafe_jax.data.trajectories import Trajectories


def moving_dot(n: int = 64, t: int = 20, size: int = 16, seed: int = 0, min_len: int = 8,
               vector: bool = False) -> Trajectories:
    rng = np.random.default_rng(seed)
    length = rng.integers(min_len, t + 1, n).astype(np.int32)
    pos = np.zeros((n, t, 2), np.float32)
    act = rng.uniform(-1, 1, (n, t, 2)).astype(np.float32)
    pos[:, 0] = rng.uniform(0.1, 0.9, (n, 2))
    for s in range(1, t):
        pos[:, s] = np.clip(pos[:, s - 1] + 0.12 * act[:, s - 1], 0.0, 1.0)
    valid = np.arange(t)[None, :] < length[:, None]
    act = np.where(valid[..., None], act, 0.0).astype(np.float32)
    grid = (np.arange(size) + 0.5) / size
    dx = grid[None, None, None, :] - pos[..., 0, None, None]
    dy = grid[None, None, :, None] - pos[..., 1, None, None]
    blob = np.exp(-(dx ** 2 + dy ** 2) / (2 * (2.5 / size) ** 2))
    img = np.zeros((n, t, size, size, 3), np.uint8)
    img[..., 0] = (255 * blob).astype(np.uint8)
    img[..., 1] = (255 * blob).astype(np.uint8)
    img[..., 2] = 40
    img = np.where(valid[..., None, None, None], img, 0).astype(np.uint8)
    label = np.where(pos[..., 0] < 0.2, -1, 1).astype(np.int8)
    label = np.where(valid, label, 0).astype(np.int8)
    obs = {"image": img}
    if vector:
        obs["proprio"] = np.where(valid[..., None], pos, 0.0).astype(np.float32)
    return Trajectories(obs=obs, action=act, label=label, state=np.where(valid[..., None], pos, 0.0).astype(np.float32),
                        is_first=np.arange(t)[None, :].repeat(n, 0) == 0,
                        is_last=np.arange(t)[None, :] == (length[:, None] - 1), length=length,
                        meta={"env": "moving_dot"}).validate()
