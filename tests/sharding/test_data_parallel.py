"""Data parallelism (unisafe_jax.sharding) on 4 CPU devices: every sharded stage reproduces its
one-device run with the same seed, and the compiled programs really are partitioned.

Needs ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` set before JAX starts (scripts/test.sh
runs this directory in its own process with it); skipped otherwise.

Reference: the same function run outside ``data_parallel`` (one device). The random draws are the
same under sharding (threefry is partitionable), so the runs differ only where XLA reassociates the
batch reductions: float32 rounding, a few ulps per step. Tolerances: ``rtol=2e-4, atol=2e-5`` on
parameters after a handful of Adam steps (Adam divides by sqrt(v), so relative rounding in a gradient
moves a parameter by about lr x that ratio); integers (episode outcomes) exactly.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

if jax.device_count() < 4:
    pytest.skip("needs 4 devices: XLA_FLAGS=--xla_force_host_platform_device_count=4 (scripts/test.sh sets it)",
                allow_module_level=True)

import unisafe_jax.world_model as wm
from tests.world_model.synthetic import moving_dot
from unisafe_jax.sharding import (
    AXIS,
    constrain_batch,
    data_parallel,
    make_mesh,
    num_shards,
    replicate,
    shard_batch,
)
from unisafe_jax.world_model.evaluate import encode_trajectories
from unisafe_jax.world_model.train import _jitted_step, init_train_state, stack_datasets, train_world_models

TOL = {"rtol": 2e-4, "atol": 2e-5}
TRAIN = wm.train_preset("smoke", steps=4, batch_size=8, seq_len=6, chunk=2, lr=1e-3, checkpoint_every=2)


def _close(a, b, **tol):
    jax.tree_util.tree_map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), **(tol or TOL)),
                           a, b)


def _devices_of(tree):
    return {len(leaf.sharding.device_set) for leaf in jax.tree_util.tree_leaves(tree)}


@pytest.fixture(scope="module")
def dots():
    return moving_dot(16, t=10, size=16, seed=0)


@pytest.fixture(scope="module")
def cfg(dots):
    return wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(dots), 2, cnn_depth=4)


def test_helpers_are_the_identity_without_a_mesh():
    x = {"a": jnp.ones((8, 3)), "b": np.zeros(5)}
    assert constrain_batch(x) is x and replicate(x) is x and shard_batch(x) is x and num_shards() == 1
    with data_parallel(1) as mesh:  # one device: no mesh at all, the single-device programs run
        assert mesh is None and num_shards() == 1 and replicate(x) is x


def test_bad_device_counts_are_refused():
    for n in (0, jax.device_count() + 1):
        with pytest.raises(ValueError, match="device"):
            make_mesh(n)
    with pytest.raises(ValueError, match="'data' axis"):
        with data_parallel(jax.make_mesh((4,), ("model",))):
            pass


def test_constrain_batch_splits_divisible_leaves_only():
    tree = {"a": jnp.ones((8, 3)), "b": jnp.ones((6,)), "c": jnp.ones(())}
    with data_parallel(4):
        assert num_shards() == 4
        out = jax.jit(lambda t: jax.tree_util.tree_map(lambda x: x * 2, constrain_batch(t)))(tree)
        placed = shard_batch(tree, axis=1)
    assert out["a"].sharding.spec == jax.sharding.PartitionSpec(AXIS)
    assert out["a"].sharding.shard_shape((8, 3)) == (2, 3)
    assert out["b"].sharding.is_fully_replicated and out["c"].sharding.is_fully_replicated
    assert placed["a"].sharding.is_fully_replicated  # axis 1 (3) does not divide by 4
    np.testing.assert_array_equal(np.asarray(out["a"]), 2 * np.ones((8, 3)))


def test_world_model_training_matches_one_device_and_all_reduces(cfg, dots, tmp_path):
    key = jax.random.PRNGKey(3)
    ref, _ = wm.train_world_model(cfg, TRAIN, key, dots, progress=False)
    with data_parallel(4):
        got, _ = wm.train_world_model(cfg, TRAIN, key, dots, out_dir=tmp_path / "wm", progress=False)
        # the compiled step is partitioned: each device takes 2 of the 8 windows, gradients all-reduced
        from unisafe_jax.world_model import sampler
        from unisafe_jax.world_model.model import failure_class_weights
        args = replicate((init_train_state(cfg, TRAIN, key), sampler.device_dataset(cfg, dots),
                          sampler.valid_starts(dots.length),
                          jnp.asarray(failure_class_weights(cfg, dots.label, dots.valid_mask()))))
        hlo = _jitted_step(cfg, TRAIN, False, True).lower(*args).compile().as_text()
    assert "all-reduce" in hlo
    assert _devices_of(got) == {4}
    _close(got, ref)
    # its checkpoint, outside the mesh: the same call finds the finished run and restores it onto one device
    again, metrics = wm.train_world_model(cfg, TRAIN, key, dots, out_dir=tmp_path / "wm", progress=False)
    assert metrics["resumed_from"] == TRAIN.steps and metrics["history"][-1]["step"] == TRAIN.steps
    assert _devices_of(again) == {1}
    _close(again, got, rtol=0, atol=0)
    # the training directory written on 4 devices, loaded with another device count, is usable there
    loaded = wm.WorldModel.load(tmp_path / "wm")
    assert _devices_of(loaded.params) == {1}
    with data_parallel(2):
        two = wm.WorldModel.load(tmp_path / "wm")
        assert _devices_of(two.params) == {2}
        enc = two.encode(dots, batch_size=8)
    _close(two.params, got, rtol=0, atol=0)
    assert np.isfinite(enc["feat"]).all()


def test_vmapped_seeds_go_one_per_device_without_communication(cfg, dots):
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    datasets = [moving_dot(16, t=10, size=16, seed=s) for s in range(4)]
    ref, _ = train_world_models(cfg, TRAIN, keys, datasets, progress=False)
    with data_parallel(4):
        got, _ = train_world_models(cfg, TRAIN, keys, datasets, progress=False)
        from unisafe_jax.world_model.train import init_train_states
        data, starts, weights = stack_datasets(cfg, datasets)
        args = shard_batch((init_train_states(cfg, TRAIN, keys), data, starts, weights))
        hlo = _jitted_step(cfg, TRAIN, True, False).lower(*args).compile().as_text()
    assert "all-reduce" not in hlo and "all-gather" not in hlo
    _close(got, ref)


def test_encoding_matches_one_device(cfg, dots):
    params, _ = wm.train_world_model(cfg, dataclasses.replace(TRAIN, steps=2), jax.random.PRNGKey(0), dots,
                                     progress=False)
    ref = encode_trajectories(params, cfg, dots, 8, jax.random.PRNGKey(2), sample=False)
    with data_parallel(4):
        got = encode_trajectories(params, cfg, dots, 8, jax.random.PRNGKey(2), sample=False)
    _close(got, ref, rtol=1e-5, atol=1e-5)
