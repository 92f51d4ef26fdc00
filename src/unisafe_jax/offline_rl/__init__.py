"""Offline task-policy learning in the world model (the paper's LOMPO baseline, appendix "Offline MBRL").

    reward.py         reward head r_hat(z, a) on frozen world-model latents (fit_reward -> RewardModel)
    lompo.py          actor-critic (SAC, return target) in imagination on r_hat - lambda u / s
                      (fit -> TaskPolicy)
    latent_policy.py  LatentActorPolicy: a TaskPolicy acting on its own posterior in the MJX closed loop

The safety filter never uses this package: it is the task policy that Table 8 filters.
"""

from unisafe_jax.offline_rl.latent_policy import LatentActorPolicy
from unisafe_jax.offline_rl.lompo import LompoConfig, TaskPolicy, fit, penalized_env, sac_config
from unisafe_jax.offline_rl.reward import RewardConfig, RewardModel, fit_reward, reward_dataset

__all__ = ["LatentActorPolicy", "LompoConfig", "TaskPolicy", "fit", "penalized_env", "sac_config", "RewardConfig",
           "RewardModel", "fit_reward", "reward_dataset"]
