"""Epistemic uncertainty of latent transitions and its conformal OOD threshold.

    jrd.py        closed-form quadratic-Renyi Jensen divergence of K diagonal Gaussians (log space)
    cauchy_schwarz.py  pairwise Cauchy-Schwarz divergence of the members (JRD without its ceiling)
    imagined.py   extra ensemble training pairs from world-model imagination (opt-in)
    ensemble.py   vmapped probabilistic ensemble of next-latent predictors, NLL training
    baselines.py  TotalUncertainty, MaxAleatoric scores
    flows.py      neural spline flow density (DensityEst baseline)
    interface.py  u = fn(z, a) for every method; all-candidate-actions variant
    conformal.py  trajectory-level class-conditional calibration of epsilon_hat
    training.py   ensemble / flow training on the shared host loop
    encoded.py    EncodedSplit: a split's posterior latents; encode, save / load, score transitions
    api.py        the stage: fit(config, key, world_model, train, calibration) -> Uncertainty
"""

from unisafe_jax.uncertainty.baselines import max_aleatoric, max_aleatoric_from_logvar, total_variance
from unisafe_jax.uncertainty.cauchy_schwarz import log_pairwise_cs, log_pairwise_cs_from_logvar, pairwise_cs_from_logvar
from unisafe_jax.uncertainty.conformal import calibrate_threshold, min_calibration_size, trajectory_scores
from unisafe_jax.uncertainty.ensemble import (EnsembleConfig, EnsembleParams, ensemble_apply, ensemble_apply_logvar,
                                              fast_inference, gaussian_nll, init_ensemble, load_ensemble,
                                              save_ensemble, train_ensemble)
from unisafe_jax.uncertainty.flows import (FlowConfig, FlowParams, flow_log_prob, init_flow, load_flow, save_flow,
                                           train_flow)
from unisafe_jax.uncertainty.interface import (ENSEMBLE_METHODS, METHODS, load_uncertainty, load_uncertainty_params, make_uncertainty_fn, uncertainty_pure,
                                               make_uncertainty_fn_all_actions)
from unisafe_jax.uncertainty.jrd import DEFAULT_FLOOR, jrd, jrd_from_logvar, log_jrd, log_jrd_from_logvar
from unisafe_jax.uncertainty.encoded import EncodedSplit, encode_split
from unisafe_jax.uncertainty.api import Uncertainty, UncertaintyConfig, calibrate, evaluate_ood, fit, uncertainty_preset

__all__ = [
    "max_aleatoric", "max_aleatoric_from_logvar", "total_variance", "calibrate_threshold",
    "min_calibration_size", "trajectory_scores", "EnsembleConfig", "EnsembleParams", "ensemble_apply",
    "ensemble_apply_logvar", "fast_inference", "gaussian_nll", "init_ensemble", "load_ensemble", "save_ensemble",
    "train_ensemble", "FlowConfig", "FlowParams", "flow_log_prob", "init_flow", "train_flow", "load_flow", "save_flow", "load_uncertainty", "load_uncertainty_params", "uncertainty_pure", "METHODS", "ENSEMBLE_METHODS",
    "make_uncertainty_fn", "make_uncertainty_fn_all_actions", "DEFAULT_FLOOR", "jrd", "jrd_from_logvar",
    "log_jrd", "log_jrd_from_logvar", "log_pairwise_cs", "log_pairwise_cs_from_logvar", "pairwise_cs_from_logvar",
    "EncodedSplit", "Uncertainty", "UncertaintyConfig", "calibrate", "encode_split", "evaluate_ood", "fit",
    "uncertainty_preset",
]
