"""A saved filter round-trips (same decisions, bit for bit) and a mismatched one is refused."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.filter import SafetyFilter, load_filter, save_filter


@pytest.fixture(scope="module")
def parts(dubins_parts):
    return dubins_parts


def _decisions(flt, seed=0):
    obs = {"image": jax.random.randint(jax.random.PRNGKey(seed), (4, 16, 16, 3), 0, 255).astype(jnp.uint8)}
    state = flt.init(4)
    out = []
    for t in range(3):
        a, state, info = flt(state, obs, jnp.array([0, 1, 2, 1]))
        out.append((np.asarray(a), np.asarray(info["q_task"]), np.asarray(info["u_task"]), np.asarray(info["halted"])))
    return out


def test_saved_filter_round_trips_bit_for_bit(parts, tmp_path):
    wm, u, value = parts
    flt = save_filter(tmp_path / "f", wm, u, value)
    again = load_filter(tmp_path / "f", expect_obs_spec={"image": ((16, 16, 3), jnp.uint8)})
    for (a1, q1, u1, h1), (a2, q2, u2, h2) in zip(_decisions(flt), _decisions(again)):
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(q1, q2)
        np.testing.assert_array_equal(u1, u2)
        np.testing.assert_array_equal(h1, h2)
    man = json.loads((tmp_path / "f" / "filter.json").read_text())
    assert man["obs_spec"] == {"image": [[16, 16, 3], "uint8"]} and man["uncertainty_method"] == "pairwise_cs"


def test_mismatched_filter_is_refused(parts, tmp_path):
    wm, u, value = parts
    save_filter(tmp_path / "f", wm, u, value)
    with pytest.raises(ValueError, match="environment gives"):
        load_filter(tmp_path / "f", expect_obs_spec={"image": ((32, 32, 3), jnp.uint8)})
    man_path = tmp_path / "f" / "filter.json"
    man = json.loads(man_path.read_text())
    man["action_space"]["dim"] = 7
    man_path.write_text(json.dumps(man))
    with pytest.raises(ValueError, match="action_space"):
        load_filter(tmp_path / "f")
    man["action_space"]["dim"] = 3
    man["parts"]["value"]["path"] = "../../elsewhere"
    man_path.write_text(json.dumps(man))
    with pytest.raises(ValueError, match="outside"):
        load_filter(tmp_path / "f")
    with pytest.raises(FileNotFoundError, match="not a saved safety filter"):
        load_filter(tmp_path / "nothing")


def test_public_entries_check_shapes(parts):
    """chex shape checks at the library boundary: a wrong batch or width fails before tracing."""
    wm, u, value = parts
    flt = SafetyFilter.from_parts(wm, u, value)
    f = u.model_config.d_in - 3
    with pytest.raises(AssertionError):
        u.score(jnp.zeros((4, f)), jnp.zeros((5, 3)))                # batch 4 vs 5
    with pytest.raises(AssertionError):
        wm.failure_margin(jnp.zeros((4, f + 1)))                     # feature width
    with pytest.raises(AssertionError):
        flt(flt.init(4), {"image": jnp.zeros((4, 16, 16, 3), jnp.uint8)}, jnp.array([0, 1]))  # 2 actions, batch 4
    assert u.score(jnp.zeros((4, f)), jnp.zeros((4, 3))).shape == (4,)
