"""Shared tiny configurations, datasets and one trained model for the world-model tests."""

import jax
import pytest

import unisafe_jax.world_model as wm
from tests.world_model.synthetic import moving_dot

# One training configuration for every test that trains, so the jitted chunk compiles once.
TRAIN = wm.train_preset("smoke", steps=300, batch_size=16, seq_len=8, chunk=10, lr=3e-3, checkpoint_every=10)


@pytest.fixture(scope="session")
def dot_train():
    return moving_dot(64, t=16, seed=0)


@pytest.fixture(scope="session")
def dot_test():
    return moving_dot(32, t=16, seed=1)


@pytest.fixture(scope="session")
def cfg(dot_train):
    return wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(dot_train), 2, cnn_depth=8)


@pytest.fixture(scope="session")
def trained(cfg, dot_train, dot_test):
    params, metrics = wm.train_world_model(cfg, TRAIN, jax.random.PRNGKey(1), dot_train, dot_test, progress=False)
    return params, metrics
