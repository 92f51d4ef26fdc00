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
from tests.evaluation.test_blocks_closed_loop import PushPolicy, ToyEnv, toy_fns
from tests.world_model.synthetic import moving_dot
from unisafe_jax.evaluation.blocks import make_closed_loop
from unisafe_jax.filter import FilterConfig
from unisafe_jax.reachability import ddqn, privileged, sac
from unisafe_jax.sharding import (
    AXIS,
    constrain_batch,
    data_parallel,
    make_mesh,
    num_shards,
    replicate,
    shard_batch,
)
from unisafe_jax.uncertainty import EnsembleConfig, train_ensemble
from unisafe_jax.uncertainty.flows import FlowConfig, train_flow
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


def test_ensemble_and_flow_training_match_one_device():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 3)).astype(np.float32)
    y = (np.sin(x[:, :1]) + 0.1 * rng.normal(size=(600, 1))).astype(np.float32)
    ecfg = EnsembleConfig(num_members=4, d_in=3, d_out=1, hidden_mults=(8, 8), batch_size=64, num_steps=20,
                          chunk_steps=10)
    fcfg = FlowConfig(dim=3, num_layers=2, hidden=16, num_bins=4, batch_size=64, num_steps=20, chunk_steps=10)
    ref_e, _ = train_ensemble(ecfg, jax.random.PRNGKey(0), x, y, progress=False)
    ref_f, _ = train_flow(fcfg, jax.random.PRNGKey(0), x, progress=False)
    with data_parallel(4):
        got_e, _ = train_ensemble(ecfg, jax.random.PRNGKey(0), x, y, progress=False)
        got_f, _ = train_flow(fcfg, jax.random.PRNGKey(0), x, progress=False)
    assert _devices_of(got_e.members) == {4} and _devices_of(got_f.net) == {4}
    _close(got_e, ref_e)
    _close(got_f, ref_f)


def test_ddqn_and_sac_in_imagination_match_one_device():
    denv = privileged.dubins_env("obstacle", discrete=True, horizon=20)
    senv = privileged.dubins_env("obstacle", discrete=False, horizon=20)
    dcfg = dataclasses.replace(ddqn.PRESETS["smoke"], num_updates=40, chunk_updates=20, num_envs=32, batch_size=64)
    scfg = dataclasses.replace(sac.PRESETS["smoke"], num_updates=20, chunk_updates=10, num_envs=32, batch_size=64)
    ref_d, _, _ = ddqn.ddqn_train(dcfg, denv, jax.random.PRNGKey(1), progress=False)
    ref_s, _, _ = sac.sac_train(scfg, senv, jax.random.PRNGKey(1), progress=False)
    with data_parallel(4):
        got_d, _, _ = ddqn.ddqn_train(dcfg, denv, jax.random.PRNGKey(1), progress=False)
        got_s, _, _ = sac.sac_train(scfg, senv, jax.random.PRNGKey(1), progress=False)
    assert got_d.env_state.obs.sharding.shard_shape(got_d.env_state.obs.shape)[0] == 32 // 4  # rollouts split
    _close(got_d.params, ref_d.params)
    _close((got_s.actor_params, got_s.critic_params), (ref_s.actor_params, ref_s.critic_params))


def test_encoding_matches_one_device(cfg, dots):
    params, _ = wm.train_world_model(cfg, dataclasses.replace(TRAIN, steps=2), jax.random.PRNGKey(0), dots,
                                     progress=False)
    ref = encode_trajectories(params, cfg, dots, 8, jax.random.PRNGKey(2), sample=False)
    with data_parallel(4):
        got = encode_trajectories(params, cfg, dots, 8, jax.random.PRNGKey(2), sample=False)
    _close(got, ref, rtol=1e-5, atol=1e-5)


def test_filtered_closed_loop_matches_one_device():
    """The batched closed loop (task policy + filter + simulator in one scan) with 8 environments split
    over 4 devices gives the same episodes, step for step."""
    run = make_closed_loop(ToyEnv(), PushPolicy(0.3, wobble=0.0), toy_fns(), FilterConfig(0.0, 0.5), 12, trace=2,
                           latent0=jnp.zeros((1,)))
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    ref = jax.device_get(run({}, keys))
    with data_parallel(4):
        out = run({}, keys)
        assert out["outcome"].sharding.shard_shape((8,)) == (2,)
        got = jax.device_get(out)
    for k in ("outcome", "length", "first_filter", "first_failure", "intervened_any", "halted_any"):
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
    assert ref["intervened_any"].all()  # the filter did act, so the comparison covers it
    _close(got["trace"], ref["trace"], rtol=0, atol=1e-6)


def test_scaling_benchmark_reports_every_device_count(tmp_path):
    from benchmarks import bench_scaling

    res = bench_scaling.main(["--preset", "smoke", "--out", str(tmp_path), "--skip-mjx", "--only", "ensemble",
                              "--device-counts", "1,4"])
    rows = res["rows"]["ensemble"]
    assert [r["devices"] for r in rows] == [1, 4] and rows[0]["efficiency"] == 1.0
    assert rows[1]["batch"] == 4 * rows[0]["batch"] and rows[1]["samples_per_s"] > 0
    assert (tmp_path / "bench_scaling.json").exists()
