"""Latent HJ reachability in imagination: safety Bellman targets, imagination envs, DDQN / SAC.

    bellman.py       safety_target, augmented_margin (l~ = min(l_z, kappa (eps - u)))
    env.py           ImaginationEnv protocol (pure reset / step, fixed horizon, auto-reset), Transition
    privileged.py    the true Dubins car as an ImaginationEnv (solver check vs the grid ground truth)
    imagination.py   world-model latent imagination env with transition uncertainty
    replay.py        pure ring-buffer replay state
    networks.py      Q-network, critic, tanh-Gaussian actor
    ddqn.py          Double DQN (discrete actions), jitted scan chunks
    sac.py           SAC with two separate critics and an annealed gamma (continuous actions)
    conservative.py  CQL / COMBO penalties, value-threshold selection, variant table
    training.py      DDQN / SAC on the shared host loop (unisafe_jax.training)
    dubins.py        the Dubins rendered start pool
    api.py           the stage: fit(config, key, world_model, uncertainty, starts) -> SafetyValue
"""

from unisafe_jax.reachability.api import (Privileged, ReachabilityConfig, SafetyValue, fit, fit_seeds,
                                          offline_transitions)
from unisafe_jax.reachability.dubins import dubins_box

__all__ = ["Privileged", "ReachabilityConfig", "SafetyValue", "dubins_box", "fit", "fit_seeds",
           "offline_transitions"]
