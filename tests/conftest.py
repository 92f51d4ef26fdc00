"""Test-wide settings. Environment variables must be set before JAX is imported."""

import os

# MuJoCo MJX on the CPU with current jaxlib: without this one step can take seconds.
_flag = "--xla_cpu_use_fusion_emitters=false"
if _flag not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

SIZE = 16


@pytest.fixture(scope="session")
def dubins_parts():
    """(world model, uncertainty, value): an untrained smoke-size world model, a pairwise C-S ensemble
    (eps_hat 2.0) and a 20-update DDQN value for 16x16 Dubins images (shared by the filter tests)."""
    from unisafe_jax.reachability import api as R
    from unisafe_jax.reachability.imagination import StartPool
    from unisafe_jax.uncertainty import Uncertainty
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig, init_ensemble
    from unisafe_jax.world_model import WorldModel, init_world_model, stoch_dim, world_model_preset

    cfg = world_model_preset("smoke", (("image", (SIZE, SIZE, 3), "uint8"),), 3)
    wm = WorldModel(cfg, init_world_model(cfg, jax.random.PRNGKey(0)))
    ecfg = EnsembleConfig(num_members=3, d_in=stoch_dim(cfg) + cfg.deter + 3, d_out=cfg.deter,
                          hidden_mults=(1, 1, 1, 1))
    u = Uncertainty("pairwise_cs", init_ensemble(ecfg, jax.random.PRNGKey(1)), ecfg, epsilon_hat=2.0, score_scale=0.5)
    pool = StartPool(stoch=jax.random.normal(jax.random.PRNGKey(2), (32, stoch_dim(cfg))),
                     deter=jax.random.normal(jax.random.PRNGKey(3), (32, cfg.deter)))
    value = R.fit(R.ReachabilityConfig(variant="unisafe", solver="ddqn", preset="smoke", updates=20),
                  jax.random.PRNGKey(4), wm, u, pool, progress=False)
    return wm, u, value
