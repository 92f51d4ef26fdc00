"""DubinsEnv (brax) against the plain dynamics, margins and renderer of ``envs.dubins``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from unisafe_jax.envs import dubins
from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig


@pytest.fixture(scope="module")
def env():
    return DubinsEnv(DubinsEnvConfig(image_size=16))


def test_step_is_the_discrete_dynamics(env):
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    s = np.asarray(state.pipeline_state)
    for t in range(8):
        a = t % 3
        state = step(state, jax.nn.one_hot(a, 3))
        s = np.asarray(dubins.step_discrete(jnp.asarray(s), jnp.asarray(a)))
        np.testing.assert_allclose(state.pipeline_state, s, atol=1e-6)
        np.testing.assert_array_equal(state.obs["image"], dubins.render(jnp.asarray(s)[None], size=16)[0])
        assert float(state.info["margin"]) == pytest.approx(float(np.hypot(s[0], s[1]) - 0.5), abs=1e-6)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_starts_are_outside_the_failure_set(env, seed):
    s = env.sample_start(jax.random.PRNGKey(seed))
    assert float(np.hypot(s[0], s[1])) >= 0.5 and float(s[2]) >= 0.0


def test_failure_and_leaving_the_box_end_the_episode(env):
    state = env.reset(jax.random.PRNGKey(0))
    into_disc = state.replace(pipeline_state=jnp.array([0.52, 0.0, np.pi]))      # heading at the disc
    nxt = env.step(into_disc, jax.nn.one_hot(1, 3))
    assert float(nxt.info["failure"]) == 1.0 and float(nxt.done) == 1.0 and float(nxt.info["cost"]) == 1.0
    leaving = state.replace(pipeline_state=jnp.array([0.99, 0.0, 0.0]))
    nxt = env.step(leaving, jax.nn.one_hot(1, 3))
    assert float(nxt.info["out_of_box"]) == 1.0 and float(nxt.done) == 1.0 and float(nxt.info["failure"]) == 0.0


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="unknown failure"):
        DubinsEnvConfig(failure="wall")
    with pytest.raises(ValueError, match="empty start region"):
        DubinsEnvConfig(start_low=(0.5, 0.0), start_high=(0.1, 0.9))
