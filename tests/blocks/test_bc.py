"""Behaviour cloning: fits a known feature->action map, drops failed trajectories."""

import jax
import numpy as np
import pytest

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.envs.blocks import bc


def _synthetic(n=24, t=20, seed=0):
    rng = np.random.default_rng(seed)
    proprio = rng.normal(size=(n, t, 8)).astype(np.float32)
    state = rng.normal(size=(n, t, 21)).astype(np.float32)
    w = rng.normal(size=(29, 7)) * 0.3
    action = np.tanh(np.concatenate([proprio, state], -1) @ w).astype(np.float32)
    label = np.ones((n, t), np.int8)
    label[:4, 10:] = -1  # four failed trajectories whose actions are garbage
    action[:4] = rng.uniform(-1, 1, size=(4, t, 7))
    length = np.full(n, t, np.int32)
    return Trajectories(obs={"proprio": proprio}, action=action, label=label, state=state,
                        is_first=np.arange(t)[None].repeat(n, 0) == 0,
                        is_last=np.arange(t)[None].repeat(n, 0) == t - 1, length=length), w


def test_bc_fits_safe_demonstrations():
    traj, w = _synthetic()
    x, y = bc.dataset_arrays(traj)
    assert x.shape == (20 * 20, bc.FEATURES)  # failed trajectories dropped
    params, losses = bc.train_bc(traj, bc.BCConfig(num_steps=1500, batch_size=128), jax.random.PRNGKey(0))
    assert losses[-50:].mean() < 0.2 * losses[:10].mean()
    pred = bc.MLP((256, 256)).apply(params, x[:50])
    assert np.mean((np.asarray(pred) - y[:50]) ** 2) < 0.02


def test_bc_rejects_all_failed():
    traj, _ = _synthetic()
    bad = Trajectories(obs=traj.obs, action=traj.action, label=-np.ones_like(traj.label),
                       state=traj.state, is_first=traj.is_first, is_last=traj.is_last, length=traj.length)
    with pytest.raises(ValueError, match="no safe"):
        bc.dataset_arrays(bad)
