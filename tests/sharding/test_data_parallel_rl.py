"""Data parallelism (unisafe_jax.sharding) on 4 CPU devices, second half: ensemble / flow training,
DDQN / SAC in imagination, the filtered closed loop, and the scaling benchmark (see
test_data_parallel.py for the reference and the tolerances)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

if jax.device_count() < 4:
    pytest.skip("needs 4 devices: XLA_FLAGS=--xla_force_host_platform_device_count=4 (scripts/test.sh sets it)",
                allow_module_level=True)

from tests.evaluation.test_blocks_closed_loop import PushPolicy, ToyEnv, toy_fns
from tests.sharding.test_data_parallel import _close, _devices_of
from unisafe_jax.evaluation.blocks import make_closed_loop
from unisafe_jax.filter import FilterConfig
from unisafe_jax.reachability import ddqn, privileged, sac
from unisafe_jax.sharding import data_parallel
from unisafe_jax.uncertainty import EnsembleConfig, train_ensemble
from unisafe_jax.uncertainty.flows import FlowConfig, train_flow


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
