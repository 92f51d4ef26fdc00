"""Runtime filter branches on constructed cases (components injected, no trained world model)."""

import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.filter import FilterConfig, FilterFns, init_filter_state, make_safety_filter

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
    np.testing.assert_array_equal(np.asarray(a_exec), [0, 1, -1, 1, -1])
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
