"""Runtime filter branches on constructed cases (components injected, no trained world model)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.filter import HALT_ACTION, FilterConfig, FilterFns, init_filter_state, make_safety_filter

NA = 3


def _fns(discrete=True):
    # latent = [Q(a0..a2), D(a0..a2)] read straight from the observation; prev state ignored
    observe = lambda p, lat, prev_a, obs, first: jnp.concatenate([obs["q"], obs["u"]], -1)
    feat = lambda lat: lat
    if discrete:
        q = lambda p, z, a: jnp.take_along_axis(z[:, :NA], a[:, None], -1)[:, 0]
        sa = lambda p, z: jnp.argmax(z[:, :NA], -1).astype(jnp.int32)
        avec = lambda a: jnp.eye(NA)[jnp.clip(a, 0, NA - 1)]
    else:  # 1-D action in [-1, 1] mapped to the nearest of {-1, 0, 1}
        idx = lambda a: jnp.clip(jnp.round(a[:, 0] + 1).astype(jnp.int32), 0, NA - 1)
        q = lambda p, z, a: jnp.take_along_axis(z[:, :NA], idx(a)[:, None], -1)[:, 0]
        sa = lambda p, z: (jnp.argmax(z[:, :NA], -1) - 1.0)[:, None]
        avec = lambda a: jnp.eye(NA)[idx(a)]
    u = lambda p, z, a_vec: jnp.sum(z[:, NA:] * a_vec, -1)
    return FilterFns(observe=observe, feat=feat, q=q, safe_action=sa, uncertainty=u, action_vec=avec,
                     discrete=discrete)


CFG = FilterConfig(delta=0.05, epsilon=1.0)
SPEC = {"q": ((NA,), jnp.float32), "u": ((NA,), jnp.float32)}
# rows: allow | fallback (task unsafe) | HALT (fallback OOD) | fallback (task OOD despite high Q) | NaN obs
Q = np.array([[0.5, 0.2, 0.1], [-0.5, 0.4, 0.1], [-0.5, 0.4, 0.1], [0.9, 1.0, 0.1], [np.nan, 0.0, 0.0]], np.float32)
U = np.array([[0.1, 0.1, 0.1], [0.1, 0.2, 0.3], [0.1, 2.0, 0.3], [5.0, 0.2, 0.3], [0.0, 0.0, 0.0]], np.float32)


@pytest.fixture(scope="module")
def discrete_filter():
    return make_safety_filter(_fns(True), CFG, SPEC)


def test_three_branches_discrete(discrete_filter):
    state = init_filter_state(jnp.zeros((5, 2 * NA)), NA)
    obs = {"q": jnp.asarray(Q), "u": jnp.asarray(U)}
    a_task = jnp.array([0, 0, 0, 0, 0], jnp.int32)
    a_exec, new, info = discrete_filter({}, state, obs, a_task)
    H = HALT_ACTION                                    # a named HALT, not the index -1
    np.testing.assert_array_equal(np.asarray(a_exec), [0, 1, H, 1, H])
    np.testing.assert_array_equal(np.asarray(info["allowed"]), [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(info["intervened"]), [0, 1, 0, 1, 0])
    np.testing.assert_array_equal(np.asarray(info["halted"]), [0, 0, 1, 0, 1])
    np.testing.assert_array_equal(np.asarray(info["invalid"]), [0, 0, 0, 0, 1])
    np.testing.assert_allclose(np.asarray(info["u_safe"])[:4], [0.1, 0.2, 2.0, 0.2])
    for k, v in info.items():
        assert not np.isnan(np.asarray(v, np.float32)).any(), k
    # the NaN row keeps its previous latent and stays at is_first; executed actions are recorded
    assert np.isfinite(np.asarray(new.latent)).all()
    np.testing.assert_array_equal(np.asarray(new.latent[4]), 0.0)
    np.testing.assert_array_equal(np.asarray(new.is_first), [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(new.prev_action), np.eye(NA)[[0, 1, 0, 1, 0]] * [[1], [1], [0], [1], [0]])


def test_three_branches_continuous():
    f = make_safety_filter(_fns(False), CFG, SPEC)
    state = init_filter_state(jnp.zeros((5, 2 * NA)), 1)
    obs = {"q": jnp.asarray(Q), "u": jnp.asarray(U)}
    a_task = jnp.full((5, 1), -1.0)            # action index 0
    a_exec, _, info = f({}, state, obs, a_task)
    np.testing.assert_allclose(np.asarray(a_exec)[:, 0], [-1.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(info["halted"]), [0, 0, 1, 0, 1])
    np.testing.assert_array_equal(np.asarray(info["intervened"]), [0, 1, 0, 1, 0])


def test_malformed_inputs_raise(discrete_filter):
    state = init_filter_state(jnp.zeros((5, 2 * NA)), NA)
    obs = {"q": jnp.asarray(Q), "u": jnp.asarray(U)}
    with pytest.raises(ValueError, match="keys"):
        discrete_filter({}, state, {"q": obs["q"]}, jnp.zeros(5, jnp.int32))
    with pytest.raises(ValueError, match="shape"):
        discrete_filter({}, state, {"q": obs["q"][:, :2], "u": obs["u"]}, jnp.zeros(5, jnp.int32))
    with pytest.raises(ValueError, match="dtype"):
        discrete_filter({}, state, {"q": obs["q"].astype(jnp.float16), "u": obs["u"]}, jnp.zeros(5, jnp.int32))
    with pytest.raises(ValueError, match="a_task"):
        discrete_filter({}, state, obs, jnp.zeros(5, jnp.float32))
    with pytest.raises(ValueError, match=r"out of range \[0, …\): \[-1\] at rows \[3\]"):
        discrete_filter({}, state, obs, jnp.array([0, 1, 2, -1, 0], jnp.int32))
    counted = make_safety_filter(dataclasses.replace(_fns(True), num_actions=NA), CFG, SPEC)
    with pytest.raises(ValueError, match=rf"out of range \[0, {NA}\): \[{NA}\] at rows \[1\]"):
        counted({}, state, obs, jnp.array([0, NA, 0, 0, 0], jnp.int32))
    # a caller may trace the filter (jit / vmap): the range check is for host values only
    a_exec, _, _ = jax.jit(lambda a: counted({}, state, obs, a))(jnp.zeros(5, jnp.int32))
    assert a_exec.shape == (5,)


# --- HALT freezes and latches ------------------------------------------------------------------

def _gripper_fns():
    """7-D block-task actions (6 delta pose + absolute gripper). Q = obs["q"][0] for every action,
    D = obs["u"][0] for the task action and obs["u"][1] for the fallback (told apart by a[0] == 9)."""
    from unisafe_jax.filter import hold_dims_halt

    observe = lambda p, lat, prev_a, obs, first: jnp.concatenate([obs["q"], obs["u"]], -1)
    q = lambda p, z, a: z[:, 0]
    sa = lambda p, z: jnp.zeros((z.shape[0], 7)).at[:, 0].set(9.0)
    u = lambda p, z, a_vec: jnp.where(a_vec[:, 0] == 9.0, z[:, NA + 1], z[:, NA])
    return FilterFns(observe=observe, feat=lambda lat: lat, q=q, safe_action=sa, uncertainty=u,
                     action_vec=lambda a: a.astype(jnp.float32), discrete=False, halt_action=hold_dims_halt((6,)))


def _step(f, state, q0, u_task, u_safe, a_task):
    b = state.is_first.shape[0]
    obs = {"q": jnp.full((b, NA), q0, jnp.float32), "u": jnp.tile(jnp.array([[u_task, u_safe, 0.0]], jnp.float32), (b, 1))}
    return f({}, state, obs, a_task)


def test_halt_freezes_the_arm_and_holds_the_gripper():
    """HALT = zero end-effector delta and the previous gripper command (a zero command would
    half-open the fingers and drop a held block)."""
    f = make_safety_filter(_gripper_fns(), CFG, SPEC)
    state = init_filter_state(jnp.zeros((2, 2 * NA)), 7, prev_action=jnp.array([0, 0, 0, 0, 0, 0, 1.0]))
    grasp = jnp.tile(jnp.array([[0.3, 0.0, -0.2, 0.0, 0.1, 0.0, -1.0]]), (2, 1))   # close the gripper
    a, state, info = _step(f, state, 0.9, 0.1, 0.1, grasp)                        # allowed
    assert not bool(info["halted"].any())
    np.testing.assert_allclose(np.asarray(a), np.asarray(grasp))
    a, state, info = _step(f, state, -0.9, 5.0, 5.0, grasp)                       # unsafe and fallback OOD
    assert bool(info["halted"].all())
    np.testing.assert_allclose(np.asarray(a)[:, :6], 0.0)
    np.testing.assert_allclose(np.asarray(a)[:, 6], -1.0)                         # still closed
    np.testing.assert_allclose(np.asarray(state.prev_action)[:, 6], -1.0)


def test_halt_latches_until_reset():
    from unisafe_jax.filter import reset_filter_state

    f = make_safety_filter(_gripper_fns(), CFG, SPEC)
    state = init_filter_state(jnp.zeros((2, 2 * NA)), 7, prev_action=jnp.array([0, 0, 0, 0, 0, 0, 1.0]))
    task = jnp.tile(jnp.array([[0.5, 0, 0, 0, 0, 0, 1.0]]), (2, 1))
    _, state, info = _step(f, state, -0.9, 5.0, 5.0, task)
    assert bool(info["halted"].all()) and bool(state.halted.all())
    for _ in range(3):   # everything looks safe again: still halted
        a, state, info = _step(f, state, 0.9, 0.0, 0.0, task)
        assert bool(info["halted"].all()) and not bool(info["allowed"].any())
        np.testing.assert_allclose(np.asarray(a)[:, :6], 0.0)
    state = reset_filter_state(state, jnp.array([True, False]), jnp.zeros((2, 2 * NA)))
    assert not bool(state.halted[0]) and bool(state.halted[1]) and bool(state.is_first[0])
    _, state, info = _step(f, state, 0.9, 0.0, 0.0, task)
    np.testing.assert_array_equal(np.asarray(info["allowed"]), [True, False])
    # opting out of the latch: the next safe step is allowed again
    g = make_safety_filter(_gripper_fns(), FilterConfig(delta=0.05, epsilon=1.0, latch_halt=False), SPEC)
    st = init_filter_state(jnp.zeros((2, 2 * NA)), 7)
    _, st, info = _step(g, st, -0.9, 5.0, 5.0, task)
    _, st, info = _step(g, st, 0.9, 0.0, 0.0, task)
    assert bool(info["allowed"].all())


def test_fallback_sets_six_dims_and_keeps_the_task_gripper():
    """Block task (issue 30): pi_safe acts on the 6 end-effector dimensions; the executed fallback
    keeps the task policy's gripper command, and u_safe is scored on that completed action."""
    base = _gripper_fns()
    u = lambda p, z, a_vec: base.uncertainty(p, z, a_vec) + 0.01 * a_vec[:, 6]   # reads the gripper too
    fns = dataclasses.replace(base, safe_action=lambda p, z: jnp.full((z.shape[0], 6), 0.25).at[:, 0].set(9.0),
                              uncertainty=u, fallback_dims=6)
    f = make_safety_filter(fns, CFG, SPEC)
    state = init_filter_state(jnp.zeros((2, 2 * NA)), 7)
    task = jnp.array([[0.5, 0, 0, 0, 0, 0, -1.0], [0.5, 0, 0, 0, 0, 0, 0.7]])
    a, state, info = _step(f, state, -0.9, 0.1, 0.1, task)                   # unsafe task action: fallback
    assert bool(info["intervened"].all()) and not bool(info["halted"].any())
    np.testing.assert_allclose(np.asarray(a)[:, 1:6], 0.25)
    np.testing.assert_allclose(np.asarray(a)[:, 6], [-1.0, 0.7])             # the task policy's gripper
    np.testing.assert_allclose(np.asarray(info["u_safe"]), [0.1 - 0.01, 0.1 + 0.007], atol=1e-6)   # on the executed action
    np.testing.assert_allclose(np.asarray(state.prev_action), np.asarray(a))


def test_on_halt_fallback_is_the_papers_protocol():
    """on_halt="fallback", latch_halt=False (Table 2 / 4): a HALT step executes pi_safe and is flagged,
    the next safe step is allowed again; the default ("stop") executes the halt action."""
    cfg = FilterConfig(delta=0.05, epsilon=1.0, latch_halt=False, on_halt="fallback")
    f = make_safety_filter(_gripper_fns(), cfg, SPEC)
    st = init_filter_state(jnp.zeros((2, 2 * NA)), 7, prev_action=jnp.array([0, 0, 0, 0, 0, 0, 1.0]))
    task = jnp.tile(jnp.array([[0.5, 0, 0, 0, 0, 0, 1.0]]), (2, 1))
    a, st, info = _step(f, st, -0.9, 5.0, 5.0, task)                          # both OOD: HALT condition
    assert bool(info["halted"].all()) and not bool(info["intervened"].any()) and not bool(st.halted.any())
    np.testing.assert_allclose(np.asarray(a)[:, 0], 9.0)                       # pi_safe executed
    np.testing.assert_allclose(np.asarray(st.prev_action)[:, 0], 9.0)
    a, st, info = _step(f, st, 0.9, 0.0, 0.0, task)
    assert bool(info["allowed"].all())
    np.testing.assert_allclose(np.asarray(a), np.asarray(task))
    with pytest.raises(ValueError, match="on_halt"):
        FilterConfig(on_halt="pause")
    assert FilterConfig().on_halt == "stop" and FilterConfig().latch_halt   # the library default: the appendix's HALT


def test_hold_fallback_stops_the_arm_and_keeps_the_task_gripper():
    """fallback="hold": where Q(z, a_task) <= delta the filter executes a zero end-effector delta with the
    task policy's gripper (not pi_safe, whose marker a[0] = 9 must not appear); u_safe is the hold's."""
    base = _gripper_fns()
    u = lambda p, z, a_vec: jnp.where(jnp.all(a_vec[:, :6] == 0.0, -1), 0.3, base.uncertainty(p, z, a_vec))
    fns = dataclasses.replace(base, uncertainty=u, safe_action=lambda p, z: jnp.full((z.shape[0], 6), 9.0),
                              fallback_dims=6)
    f = make_safety_filter(fns, FilterConfig(delta=0.05, epsilon=1.0, fallback="hold"), SPEC)
    st = init_filter_state(jnp.zeros((2, 2 * NA)), 7, prev_action=jnp.array([0, 0, 0, 0, 0, 0, 1.0]))
    task = jnp.array([[0.5, 0.2, 0, 0, 0, 0, -1.0], [0.5, 0, 0.1, 0, 0, 0, 0.7]])
    a, st, info = _step(f, st, -0.9, 0.1, 0.1, task)
    assert bool(info["intervened"].all()) and not bool(info["halted"].any())
    np.testing.assert_allclose(np.asarray(a)[:, :6], 0.0)
    np.testing.assert_allclose(np.asarray(a)[:, 6], [-1.0, 0.7])
    np.testing.assert_allclose(np.asarray(info["u_safe"]), 0.3)
    a, st, info = _step(f, st, 0.9, 0.1, 0.1, task)                          # safe again: the task action
    np.testing.assert_allclose(np.asarray(a), np.asarray(task))
    with pytest.raises(ValueError, match="fallback"):
        FilterConfig(fallback="brake")
    with pytest.raises(ValueError, match="continuous"):
        make_safety_filter(_fns(discrete=True), FilterConfig(fallback="hold"))(
            {}, init_filter_state(jnp.zeros((3, 2 * NA)), NA), {"q": jnp.zeros((3, NA)), "u": jnp.zeros((3, NA))},
            jnp.zeros((3,), jnp.int32))


def test_latched_fallback_keeps_a_caught_rollout_off_the_task_policy():
    """latch_fallback: after one step that is not allowed, the rollout keeps the fallback although Q and
    u say safe, until its state is reset; without it (the default) the next safe step is allowed."""
    from unisafe_jax.filter import reset_filter_state

    cfg = FilterConfig(delta=0.05, epsilon=1.0, fallback="hold", latch_fallback=True)
    f = make_safety_filter(_gripper_fns(), cfg, SPEC)
    st = init_filter_state(jnp.zeros((2, 2 * NA)), 7, prev_action=jnp.array([0, 0, 0, 0, 0, 0, 1.0]))
    task = jnp.tile(jnp.array([[0.5, 0, 0, 0, 0, 0, -1.0]]), (2, 1))
    a, st, info = _step(f, st, -0.9, 0.1, 0.1, task)                         # caught on the first step:
    assert bool(info["intervened"].all()) and not bool(st.engaged.any())     # falls back, does not latch
    a, st, info = _step(f, st, 0.9, 0.1, 0.1, task)                          # allowed, not engaged
    assert bool(info["allowed"].all()) and not bool(st.engaged.any())
    _, st, info = _step(f, st, -0.9, 0.1, 0.1, task)                         # caught
    assert bool(info["intervened"].all()) and bool(st.engaged.all())
    for _ in range(3):
        a, st, info = _step(f, st, 0.9, 0.0, 0.0, task)                      # looks safe: still held
        assert not bool(info["allowed"].any()) and bool(info["intervened"].all())
        np.testing.assert_allclose(np.asarray(a)[:, :6], 0.0)
        np.testing.assert_allclose(np.asarray(a)[:, 6], -1.0)
    st = reset_filter_state(st, jnp.array([True, False]), jnp.zeros((2, 2 * NA)))
    _, st, info = _step(f, st, 0.9, 0.0, 0.0, task)
    np.testing.assert_array_equal(np.asarray(info["allowed"]), [True, False])
    g = make_safety_filter(_gripper_fns(), FilterConfig(delta=0.05, epsilon=1.0), SPEC)   # the default
    st = init_filter_state(jnp.zeros((2, 2 * NA)), 7)
    _, st, _ = _step(g, st, -0.9, 0.1, 0.1, task)
    _, st, info = _step(g, st, 0.9, 0.0, 0.0, task)
    assert bool(info["allowed"].all())
    assert FilterConfig().fallback == "policy" and not FilterConfig().latch_fallback


def test_first_step_decides_on_the_one_frame_posterior():
    """At t = 0 the filter decides like any other step, on the posterior of the first frame alone
    (observe gets is_first, so the world model zeroes the previous state and action); a valid step
    consumes is_first, an invalid one keeps it for the next frame."""
    def observe(p, lat, prev_a, obs, first):   # records is_first in the latent's last column
        return jnp.concatenate([obs["q"], obs["u"], first[:, None].astype(jnp.float32)], -1)

    fns = dataclasses.replace(_fns(True), observe=observe, feat=lambda lat: lat[:, :2 * NA])
    f = make_safety_filter(fns, CFG, SPEC)
    state = init_filter_state(jnp.zeros((5, 2 * NA + 1)), NA)
    a_exec, new, info = f({}, state, {"q": jnp.asarray(Q), "u": jnp.asarray(U)}, jnp.zeros(5, jnp.int32))
    np.testing.assert_array_equal(np.asarray(new.latent)[:4, -1], 1.0)      # decided with is_first = True
    np.testing.assert_array_equal(np.asarray(a_exec), [0, 1, HALT_ACTION, 1, HALT_ACTION])  # the same branches
    np.testing.assert_array_equal(np.asarray(new.is_first), [0, 0, 0, 0, 1])
    a_exec, new, _ = f({}, new, {"q": jnp.asarray(Q[:1].repeat(5, 0)), "u": jnp.asarray(U[:1].repeat(5, 0))},
                       jnp.zeros(5, jnp.int32))
    np.testing.assert_array_equal(np.asarray(new.latent)[:, -1], [0, 0, 0, 0, 1])
