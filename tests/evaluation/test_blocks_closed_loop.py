"""The block task's batched closed loop on a toy environment with the block env's interface.

The toy: a scalar ``x`` that the first action dimension moves; failure (absorbing, episode ends) at
``x >= 1``, success at step 8 below it. The filter's parts are hand-written (Q = 1 - (x + a0): the
next state's margin; u = |a1|), so every expected number below is worked out by hand, not by
the code under test.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from unisafe_jax.evaluation.blocks import (
    ReplayPolicy,
    lead_times,
    paired_outcomes,
    make_closed_loop,
    outcome_rates,
    trace_trajectories,
)
from unisafe_jax.filter import FilterConfig, FilterFns, hold_dims_halt

T = 12


class ToyEnv:
    cfg = SimpleNamespace(obs_mode="dict", image_size=4, max_steps=T)

    def _obs(self, x):
        img = jnp.full((4, 4, 3), jnp.clip(x * 100, 0, 255)).astype(jnp.uint8)
        return {"front": img, "wrist": img, "ee_pose": jnp.zeros(7).at[0].set(x), "x": x}

    def reset(self, key):
        x = jax.random.uniform(key, (), minval=0.0, maxval=0.3)
        info = {"t": jnp.zeros((), jnp.int32), "label": jnp.ones((), jnp.int32), "outcome": jnp.zeros((), jnp.int32)}
        return State(pipeline_state=None, obs=self._obs(x), reward=jnp.zeros(()), done=jnp.zeros(()), metrics={},
                     info=info)

    def step(self, state, action):
        x = state.obs["x"] + action[0]
        t = state.info["t"] + 1
        failed = (state.info["label"] < 0) | (x >= 1.0)
        success = (t >= 8) & ~failed
        outcome = jnp.where(failed, -1, jnp.where(success, 1, 0)).astype(jnp.int32)
        done = failed | success | (t >= T)
        info = {"t": t, "label": jnp.where(failed, -1, 1).astype(jnp.int32), "outcome": outcome}
        return state.replace(obs=self._obs(x), done=done.astype(jnp.float32), info=info)


class PushPolicy:
    """Pushes x by ``speed`` per step; the second dimension (what u reads) is ``wobble``."""

    def __init__(self, speed, wobble=0.0):
        self.speed, self.wobble = speed, wobble

    def init(self, key, state):
        return {}

    def act(self, carry, state):
        return carry, jnp.zeros(7).at[0].set(self.speed).at[1].set(self.wobble).at[6].set(-1.0)


def toy_fns(safe_wobble=0.0):
    def observe(params, latent, prev_a, obs, is_first):
        return obs["ee_pose"][:, 0]
    q = lambda p, z, a: 1.0 - (z[:, 0] + a[:, 0])
    safe = lambda p, z: jnp.zeros((z.shape[0], 7)).at[:, 1].set(safe_wobble).at[:, 6].set(-1.0)
    u = lambda p, z, a: jnp.abs(a[:, 1])
    return FilterFns(observe, lambda lat: lat[:, None], q, safe, u, lambda a: a.astype(jnp.float32), False,
                     halt_action=hold_dims_halt((6,)))


def _run(policy, fns=None, config=None, b=4, trace=0, **kw):
    run = make_closed_loop(ToyEnv(), policy, fns, config, T, trace=trace,
                           latent0=None if fns is None else jnp.zeros((1,)), **kw)
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    x0 = np.asarray(jax.vmap(lambda k: ToyEnv().reset(jax.random.split(k)[0]).obs["x"])(keys))
    return jax.device_get(run({}, keys)), x0


def test_unfiltered_fast_push_fails_at_the_expected_step():
    out, x0 = _run(PushPolicy(0.3))
    # x_t = x0 + 0.3 t crosses 1 at the first t with x0 + 0.3 t >= 1; the env labels it then and ends
    t_fail = np.ceil((1.0 - x0) / 0.3 - 1e-6).astype(int)
    assert (out["outcome"] == -1).all()
    np.testing.assert_array_equal(out["length"], t_fail)           # steps 0 .. t_fail - 1 recorded
    np.testing.assert_array_equal(out["first_failure"], t_fail)     # the state after the last step is the failure
    assert (out["filtered"] == 0).all() and not out["halted_any"].any()


def test_unfiltered_slow_push_succeeds():
    out, _ = _run(PushPolicy(0.05))
    assert (out["outcome"] == 1).all() and (out["length"] == 8).all()
    r = outcome_rates(out)
    assert r["success"] == 1.0 and r["failure"] == 0.0 and r["episodes"] == 4


def test_filter_stops_the_push_before_the_boundary():
    # Q(task) = 1 - (x + 0.3) > delta = 0.1 allows while x < 0.6; then the safe action (a0 = 0) holds x
    out, x0 = _run(PushPolicy(0.3), toy_fns(), FilterConfig(delta=0.1, epsilon=0.5), trace=2)
    assert (out["outcome"] == 1).all(), "the filter should keep every episode below x = 1"
    allowed_steps = np.ceil((0.6 - x0) / 0.3 - 1e-6).astype(int)    # steps with x_t < 0.6
    np.testing.assert_array_equal(out["first_filter"], allowed_steps)
    np.testing.assert_allclose(out["filtered"], (8 - allowed_steps) / 8)
    assert out["intervened_any"].all() and not out["halted_any"].any()
    np.testing.assert_array_equal(out["low_value_steps"], 8 - allowed_steps)   # the value's doing, every one
    np.testing.assert_array_equal(out["ood_steps"], 0)
    tr = out["trace"]
    assert tr["front"].shape == (2, T, 4, 4, 3) and tr["u_task"].shape == (2, T)
    i = 0
    k = allowed_steps[i]
    np.testing.assert_allclose(tr["action"][i, :k, 0], 0.3)
    np.testing.assert_allclose(tr["action"][i, k:8, 0], 0.0)


def test_an_ood_task_action_counts_as_the_uncertaintys_doing():
    # u(task) = |wobble| = 1 > eps = 0.5 at every step, Q(task) = 1 - (x + 0.05) > delta throughout (x < 0.3):
    # every one of the 8 steps falls back (the fallback does not wobble), each for the uncertainty alone
    out, _ = _run(PushPolicy(0.05, wobble=1.0), toy_fns(), FilterConfig(delta=0.1, epsilon=0.5))
    np.testing.assert_array_equal(out["ood_steps"], 8)
    np.testing.assert_array_equal(out["low_value_steps"], 0)
    unfiltered, _ = _run(PushPolicy(0.05, wobble=1.0))
    assert (unfiltered["ood_steps"] == 0).all() and (unfiltered["low_value_steps"] == 0).all()


def test_halt_holds_the_gripper_and_latches():
    # the fallback itself is OOD (u = 5 > eps): HALT, which zeroes motion and keeps the gripper command
    out, _ = _run(PushPolicy(0.3), toy_fns(safe_wobble=5.0), FilterConfig(delta=0.1, epsilon=0.5), trace=1)
    assert out["halted_any"].all()
    tr = out["trace"]
    k = int(out["first_filter"][0])
    assert tr["halted"][0, k:8].all(), "HALT latches until the episode ends"
    np.testing.assert_allclose(tr["action"][0, k:8, :6], 0.0)
    np.testing.assert_allclose(tr["action"][0, k:8, 6], -1.0)   # the previous (closing) gripper command held


def test_latched_fallback_keeps_a_caught_episode_off_the_task_policy():
    """A fallback that pulls back (a0 = -0.3) lets Q(task) recover, so the least-restrictive filter hands
    the push back and forth; with latch_fallback the episode stays with the fallback from its first catch,
    and with fallback="hold" it stays still there (zero motion, the task's closing gripper)."""
    def back_fns():
        f = toy_fns()
        return FilterFns(f.observe, f.feat, f.q, lambda p, z: jnp.zeros((z.shape[0], 7)).at[:, 0].set(-0.3).at[:, 6].set(-1.0),
                         f.uncertainty, f.action_vec, False, halt_action=f.halt_action)

    cfg = dict(delta=0.1, epsilon=0.5)
    free, x0 = _run(PushPolicy(0.3), back_fns(), FilterConfig(**cfg), trace=4)
    k = np.ceil((0.6 - x0) / 0.3 - 1e-6).astype(int)              # the first step with x_t >= 0.6
    np.testing.assert_array_equal(free["first_filter"], k)
    live = free["trace"]["live"]
    assert all(free["trace"]["allowed"][i, k[i] + 1:][live[i, k[i] + 1:]].any() for i in range(4)), \
        "without the latch the filter hands the push back after the pull-back"
    stay, _ = _run(PushPolicy(0.3), back_fns(), FilterConfig(**cfg, latch_fallback=True), trace=4)
    hold, _ = _run(PushPolicy(0.3), back_fns(), FilterConfig(**cfg, fallback="hold", latch_fallback=True), trace=4)
    for out, a0 in ((stay, -0.3), (hold, 0.0)):
        np.testing.assert_array_equal(out["first_filter"], k)
        tr = out["trace"]
        for i in range(4):
            after = slice(k[i], int(out["length"][i]))
            assert not tr["allowed"][i, after].any()
            np.testing.assert_allclose(tr["action"][i, after, 0], a0)
            np.testing.assert_allclose(tr["action"][i, after, 6], -1.0)
    assert (hold["outcome"] == 1).all()                            # held below x = 1 to the success step
    np.testing.assert_allclose(hold["filtered"], (8 - k) / 8)


def test_replay_reproduces_recorded_actions():
    out, _ = _run(PushPolicy(0.3), record_actions=True)
    acts = out["actions"]
    assert acts.shape == (4, T, 7)
    run = make_closed_loop(ToyEnv(), ReplayPolicy(), None, None, T, record_actions=True)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    rep = jax.device_get(run({}, keys, jnp.asarray(acts)))
    np.testing.assert_array_equal(rep["outcome"], out["outcome"])
    np.testing.assert_array_equal(rep["first_failure"], out["first_failure"])
    np.testing.assert_allclose(rep["actions"], acts)


def test_lead_times_by_hand():
    out = {"first_filter": np.array([2, -1, 7, 5]), "reference_failure": np.array([6, 4, 7, 3])}
    r = lead_times(out)
    assert r["acted_rate"] == 0.75
    assert r["acted_before_failure_rate"] == 0.25        # only the first acted strictly before
    assert r["lead_steps_median"] == 0.0                   # leads 4, 0, -2
    assert r["lead_steps_mean"] == pytest.approx(2 / 3)


def test_paired_outcomes_by_hand():
    ref = {"outcome": np.array([1, 1, 1, -1, -1, 0, 1]), "length": np.array([60, 65, 70, 80, 75, 100, 62])}
    out = {"outcome": np.array([-1, -1, 0, 1, -1, -1, 1]), "first_filter": np.array([55, 3, 10, 20, -1, 50, 40])}
    r = paired_outcomes(out, ref)
    assert (r["success_to_failure"], r["success_to_incomplete"], r["failure_to_success"],
            r["incomplete_to_failure"], r["failure_to_incomplete"], r["incomplete_to_success"]) == (2, 1, 1, 1, 0, 0)
    assert sum(v for k, v in r.items() if k.count("_to_") == 1 and isinstance(v, int)) == 5   # unchanged episodes not counted
    assert r["steps_before_reference_success"] == [4, 61]                                     # 59 - 55, 64 - 3
    assert r["steps_before_reference_success_median"] == 32.5
    with pytest.raises(ValueError, match="reference"):
        paired_outcomes({"outcome": np.zeros(3), "first_filter": np.zeros(3)}, ref)


def test_trace_trajectories_lengths():
    out, _ = _run(PushPolicy(0.05), trace=2)
    traj = trace_trajectories(out["trace"])
    np.testing.assert_array_equal(traj.length, [8, 8])
    assert traj.obs["front"].dtype == np.uint8 and traj.action.shape == (2, T, 7)


def test_bad_configurations_are_refused():
    with pytest.raises(ValueError, match="config= and latent0="):
        make_closed_loop(ToyEnv(), PushPolicy(0.1), toy_fns(), None, T)
    env = ToyEnv()
    env.cfg = SimpleNamespace(obs_mode="vector", image_size=None, max_steps=T)
    with pytest.raises(ValueError, match="obs_mode='dict'"):
        make_closed_loop(env, PushPolicy(0.1), None, None, T)


class ParamPushPolicy:
    """PushPolicy whose speed comes in as the closed loop's ``policy_params`` (traced, not a constant)."""

    def init(self, key, state):
        return {}

    def act(self, carry, state, params):
        return carry, jnp.zeros(7).at[0].set(params["speed"]).at[6].set(-1.0)


def test_policy_params_reach_the_policy_and_one_compilation_serves_two_speeds():
    run = make_closed_loop(ToyEnv(), ParamPushPolicy(), None, None, T)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    fast = jax.device_get(run({}, keys, None, {"speed": jnp.float32(0.3)}))
    slow = jax.device_get(run({}, keys, None, {"speed": jnp.float32(0.05)}))
    ref_fast, _ = _run(PushPolicy(0.3))
    ref_slow, _ = _run(PushPolicy(0.05))
    np.testing.assert_array_equal(fast["length"], ref_fast["length"])
    np.testing.assert_array_equal(fast["outcome"], ref_fast["outcome"])
    np.testing.assert_array_equal(slow["outcome"], ref_slow["outcome"])
    assert run._cache_size() == 1
