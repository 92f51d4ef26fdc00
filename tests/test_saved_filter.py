"""A saved filter round-trips (same decisions, bit for bit) and a mismatched one is refused."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.filter import load_filter, save_filter
from unisafe_jax.reachability import api as R
from unisafe_jax.reachability.imagination import StartPool
from unisafe_jax.uncertainty import Uncertainty
from unisafe_jax.uncertainty.ensemble import EnsembleConfig, init_ensemble
from unisafe_jax.world_model import WorldModel, init_world_model, stoch_dim, world_model_preset


@pytest.fixture(scope="module")
def parts():
    cfg = world_model_preset("smoke", (("image", (16, 16, 3), "uint8"),), 3)
    wm = WorldModel(cfg, init_world_model(cfg, jax.random.PRNGKey(0)))
    ecfg = EnsembleConfig(num_members=3, d_in=stoch_dim(cfg) + cfg.deter + 3, d_out=cfg.deter, hidden_mults=(1, 1, 1, 1))
    u = Uncertainty("pairwise_cs", init_ensemble(ecfg, jax.random.PRNGKey(1)), ecfg, epsilon_hat=2.0, score_scale=0.5)
    pool = StartPool(stoch=jax.random.normal(jax.random.PRNGKey(2), (32, stoch_dim(cfg))),
                     deter=jax.random.normal(jax.random.PRNGKey(3), (32, cfg.deter)))
    value = R.fit(R.ReachabilityConfig(variant="unisafe", solver="ddqn", preset="smoke", updates=20), jax.random.PRNGKey(4),
                  wm, u, pool, progress=False)
    return wm, u, value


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
    man["action_dim"] = 7
    man_path.write_text(json.dumps(man))
    with pytest.raises(ValueError, match="action_dim"):
        load_filter(tmp_path / "f")
    man["action_dim"] = 3
    man["parts"]["value"] = "../../elsewhere"
    man_path.write_text(json.dumps(man))
    with pytest.raises(ValueError, match="outside"):
        load_filter(tmp_path / "f")
    with pytest.raises(FileNotFoundError, match="not a saved safety filter"):
        load_filter(tmp_path / "nothing")
