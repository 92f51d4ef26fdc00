"""Filter invariants, property-tested (hypothesis) on injected components: Q and uncertainty are
read from the observation, so every combination of values, NaN and inf can be drawn."""

import dataclasses

import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from unisafe_jax.filter import HALT_ACTION, FilterConfig, init_filter_state, make_safety_filter, reset_filter_state

from tests.test_filter import NA, SPEC, _fns

B = 6
FNS = _fns(True)
values = st.floats(-3, 3, width=32) | st.sampled_from([np.nan, np.inf, -np.inf])
obs_q = arrays(np.float32, (B, NA), elements=values)
obs_u = arrays(np.float32, (B, NA), elements=st.floats(0, 3, width=32) | st.sampled_from([np.nan, np.inf]))
tasks = arrays(np.int32, (B,), elements=st.integers(0, NA - 1))
deltas = st.floats(-1, 1, width=32)
_FILTERS = {}


def _filter(delta, epsilon=1.0, latch=True):
    key = (float(delta), float(epsilon), latch)
    if key not in _FILTERS:
        _FILTERS[key] = make_safety_filter(FNS, FilterConfig(delta=float(delta), epsilon=epsilon, latch_halt=latch),
                                           SPEC)
    return _FILTERS[key]


def _decide(q, u, a, delta=0.05, state=None):
    state = init_filter_state(jnp.zeros((q.shape[0], 2 * NA)), NA) if state is None else state
    a_exec, new, info = _filter(delta)({}, state, {"q": jnp.asarray(q), "u": jnp.asarray(u)}, jnp.asarray(a))
    return np.asarray(a_exec), new, {k: np.asarray(v) for k, v in info.items()}


SETTINGS = settings(max_examples=40, deadline=None)


@SETTINGS
@given(q=obs_q, u=obs_u, a=tasks)
def test_decisions_are_never_nan_and_take_one_branch(q, u, a):
    a_exec, _, info = _decide(q, u, a)
    for k in ("q_task", "u_task", "u_safe", "value"):
        assert not np.isnan(info[k]).any(), k
    branches = info["allowed"].astype(int) + info["intervened"].astype(int) + info["halted"].astype(int)
    assert (branches == 1).all()
    assert (((a_exec >= 0) & (a_exec < NA)) == ~info["halted"]).all() and (a_exec[info["halted"]] == HALT_ACTION).all()


@SETTINGS
@given(q=obs_q, u=obs_u, a=tasks)
def test_any_non_finite_input_halts(q, u, a):
    _, _, info = _decide(q, u, a)
    bad = ~np.isfinite(q).all(-1) | ~np.isfinite(u).all(-1)
    assert info["halted"][bad].all() and info["invalid"][bad].all()


@SETTINGS
@given(q=obs_q, u=obs_u, a=tasks)
def test_allowed_task_actions_pass_unchanged(q, u, a):
    a_exec, _, info = _decide(q, u, a)
    np.testing.assert_array_equal(a_exec[info["allowed"]], a[info["allowed"]])
    np.testing.assert_array_equal(a_exec[info["halted"]], HALT_ACTION)


@SETTINGS
@given(q=obs_q, u=obs_u, a=tasks, d1=deltas, d2=deltas)
def test_raising_delta_never_turns_a_fallback_into_an_allow(q, u, a, d1, d2):
    lo, hi = min(d1, d2), max(d1, d2)
    _, _, info_lo = _decide(q, u, a, lo)
    _, _, info_hi = _decide(q, u, a, hi)
    assert not (info_hi["allowed"] & ~info_lo["allowed"]).any()


@SETTINGS
@given(q=obs_q, u=obs_u, a=tasks)
def test_batch_one_and_batched_decisions_agree(q, u, a):
    a_exec, _, info = _decide(q, u, a)
    for i in range(B):
        a1, _, info1 = _decide(q[i:i + 1], u[i:i + 1], a[i:i + 1])
        assert a1[0] == a_exec[i]
        for k in ("allowed", "intervened", "halted"):
            assert info1[k][0] == info[k][i], k


@SETTINGS
@given(q=obs_q, u=obs_u, a=tasks)
def test_halt_latches_until_reset(q, u, a):
    _, state, info = _decide(q, u, a)
    safe_q = np.full((B, NA), 0.5, np.float32)          # every action safe and in distribution
    safe_u = np.zeros((B, NA), np.float32)
    for _ in range(2):
        _, state, info2 = _decide(safe_q, safe_u, a, state=state)
        assert info2["halted"][info["halted"]].all()      # latched rows stay halted
        assert info2["allowed"][~info["halted"]].all()     # the others are allowed
    state = reset_filter_state(state, jnp.ones((B,), bool), jnp.zeros((B, 2 * NA)))
    _, _, info3 = _decide(safe_q, safe_u, a, state=state)
    assert info3["allowed"].all()
