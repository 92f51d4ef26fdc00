"""unisafe_jax: uncertainty-aware latent safety filters in JAX/Flax.

Pipeline (one subpackage per stage):

    envs/          Dubins car (dynamics, margins, renderer), MJX Franka block plucking
    groundtruth/   grid value iteration for the privileged Dubins safety value
    data/          trajectory container, on-disk format, vmapped collection
    world_model/   Dreamer RSSM with a failure-margin head
    uncertainty/   vmapped ensemble, Jensen-Renyi divergence, baselines, conformal calibration
    reachability/  safety Bellman targets, imagination, DDQN and SAC solvers
    filter.py      runtime safety filter (allow / fallback / HALT)
    metrics.py     classification against ground truth, rollout statistics
"""

__version__ = "0.1.0"
