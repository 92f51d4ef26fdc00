"""BraxSafetyFilter: per-environment decisions under jit(vmap) equal the batched filter's, brax's
training wrappers compose, a HALT ends a discrete episode, bad observations are refused."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig
from unisafe_jax.wrappers import BraxSafetyFilter

from tests.conftest import SIZE
from tests.wrappers.conftest import make_filter

B, T = 4, 6


@pytest.fixture(scope="module")
def env():
    return DubinsEnv(DubinsEnvConfig(image_size=SIZE))


def _task_actions(t):
    """Scores (B, 3) whose argmax cycles through the three actions."""
    return jax.nn.one_hot((jnp.arange(B) + t) % 3, 3)


def test_vmapped_wrapper_matches_the_batched_filter(dubins_parts, env):
    flt = make_filter(dubins_parts)
    wrapped = BraxSafetyFilter(env, flt)
    reset, step = jax.jit(jax.vmap(wrapped.reset)), jax.jit(jax.vmap(wrapped.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), B))
    fstate = flt.init(B)                      # the reference: one batched filter over the same frames
    for t in range(T):
        obs = state.obs
        a_ref, fstate, d = flt(fstate, obs, jnp.argmax(_task_actions(t), -1).astype(jnp.int32))
        state = step(state, _task_actions(t))
        np.testing.assert_array_equal(np.asarray(state.info["filter_allowed"]) > 0, np.asarray(d["allowed"]))
        np.testing.assert_array_equal(np.asarray(state.info["filter_halted"]) > 0, np.asarray(d["halted"]))
        for k in ("q_task", "u_task", "u_safe", "value"):          # the filter's names, prefixed
            np.testing.assert_allclose(state.info[f"filter_{k}"], d[k], rtol=1e-5, atol=1e-6)
        # exactly one branch per environment, and the environment received what was decided
        branches = sum(np.asarray(state.info[k]) for k in ("filter_allowed", "filter_intervened", "filter_halted"))
        np.testing.assert_array_equal(branches, 1.0)
        executed = np.where(np.asarray(d["halted"]), np.asarray(d["safe_action"]), np.asarray(a_ref))
        np.testing.assert_array_equal(np.argmax(np.asarray(state.info["filter_action"]), -1), executed)
        if bool(np.any(np.asarray(state.done))):
            break


def test_allowed_task_action_passes_unchanged(dubins_parts, env):
    flt = make_filter(dubins_parts, delta=-1e9, epsilon=1e30)       # everything allowed
    wrapped = BraxSafetyFilter(env, flt)
    state = jax.jit(jax.vmap(wrapped.reset))(jax.random.split(jax.random.PRNGKey(1), B))
    plain = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), B))
    step, plain_step = jax.jit(jax.vmap(wrapped.step)), jax.jit(jax.vmap(env.step))
    for t in range(3):
        state, plain = step(state, _task_actions(t)), plain_step(plain, _task_actions(t))
        np.testing.assert_array_equal(state.info["filter_allowed"], 1.0)
        np.testing.assert_allclose(state.pipeline_state, plain.pipeline_state, atol=1e-6)
        np.testing.assert_array_equal(state.info["env_cost"], plain.info["cost"])   # the env's own cost is kept
        np.testing.assert_array_equal(state.info["cost"], 0.0)                   # cost: the filter overrode


def test_halt_ends_a_discrete_episode(dubins_parts, env):
    flt = make_filter(dubins_parts, epsilon=-1e30)                  # every transition OOD -> HALT
    wrapped = BraxSafetyFilter(env, flt)
    state = jax.jit(jax.vmap(wrapped.reset))(jax.random.split(jax.random.PRNGKey(2), B))
    state = jax.jit(jax.vmap(wrapped.step))(state, _task_actions(0))
    np.testing.assert_array_equal(state.info["filter_halted"], 1.0)
    np.testing.assert_array_equal(state.done, 1.0)


def test_filter_restarts_on_each_auto_reset_episode(dubins_parts, env):
    """brax's AutoResetWrapper zeroes done before stepping the inner env: the filter must still see
    the boundary (EpisodeWrapper's episode_done / its own filter_done) and restart on the first step
    of every episode: with episode_length 3 that is steps 0, 3, 6."""
    from brax.envs.wrappers.training import wrap

    flt = make_filter(dubins_parts, delta=-1e9, epsilon=1e30)       # always allow: no HALT ends episodes
    far = DubinsEnv(DubinsEnvConfig(image_size=SIZE, start_low=(-0.2, 0.8), start_high=(0.2, 0.9)))
    env_t = wrap(BraxSafetyFilter(far, flt), episode_length=3, action_repeat=1)
    state = jax.jit(env_t.reset)(jax.random.split(jax.random.PRNGKey(5), B))
    step = jax.jit(env_t.step)
    straight = jnp.tile(jax.nn.one_hot(1, 3), (B, 1))
    new = []
    for t in range(7):
        state = step(state, straight)
        new.append(np.asarray(state.info["filter_new_episode"]))
    ends = np.asarray([t for t in range(7) if t % 3 == 0])
    for t in range(7):
        np.testing.assert_array_equal(new[t], 1.0 if t in ends else 0.0, err_msg=f"step {t}")


def test_brax_training_wrappers_compose_and_reset_the_filter(dubins_parts, env):
    from brax.envs.wrappers.training import wrap

    flt = make_filter(dubins_parts, epsilon=-1e30)                  # HALT at once: every step ends an episode
    env_t = wrap(BraxSafetyFilter(env, flt), episode_length=5, action_repeat=1)
    state = jax.jit(env_t.reset)(jax.random.split(jax.random.PRNGKey(3), B))
    step = jax.jit(env_t.step)
    for t in range(3):
        state = step(state, _task_actions(t))
        # every step halts and ends its episode; the next step starts a new one (filter restarted)
        np.testing.assert_array_equal(state.done, 1.0)
        np.testing.assert_array_equal(state.info["filter_halted"], 1.0)
        np.testing.assert_array_equal(state.info["filter_new_episode"], 1.0)
    assert state.info["safety_filter"].halted.shape == (B, 1)


def test_wrong_observations_are_refused(dubins_parts):
    flt = make_filter(dubins_parts)
    big = DubinsEnv(DubinsEnvConfig(image_size=2 * SIZE))
    with pytest.raises(ValueError, match=r"obs\['image'\] has shape \(32, 32, 3\), expected \(16, 16, 3\)"):
        BraxSafetyFilter(big, flt).reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="observation keys"):
        BraxSafetyFilter(big, flt, obs_fn=lambda s: s.obs["image"]).reset(jax.random.PRNGKey(0))
