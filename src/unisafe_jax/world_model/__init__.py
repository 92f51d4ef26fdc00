"""Latent world model: DreamerV3 RSSM in Flax with a failure-margin head.

    config.py      WorldModelConfig / TrainConfig, presets
    networks.py    Linen blocks: CNN / MLP encoders and decoders, LayerNorm GRU
    rssm.py        RSSMState, img_step, observe, imagine, prior_ensemble
    model.py       parameters, encode / decode / failure margin, loss
    sampler.py     sequence windows sampled inside jit
    train_state.py the optimiser and a fresh training state
    train.py       jitted scan chunks, host loop, resumable checkpoints
    checkpoint.py  orbax save / restore, load_world_model
    evaluate.py    encode_trajectories, held-out metrics, open-loop frames
    api.py         the stage: fit(config, train_config, key, trajectories) -> WorldModel
"""

from unisafe_jax.world_model.checkpoint import load_world_model
from unisafe_jax.world_model.config import (TrainConfig, WorldModelConfig, feat_dim, obs_spec_from_trajectories,
                                            stoch_dim, train_preset, world_model_preset)
from unisafe_jax.world_model.evaluate import encode_trajectories, evaluate_world_model, open_loop_frames
from unisafe_jax.world_model.model import (decode, encode, failure_class_weights, failure_logit, failure_margin,
                                           init_world_model, obs_step, observe, world_model_loss)
from unisafe_jax.world_model.rssm import (RSSMState, get_feat, imagine, img_step, initial_state, kl_divergence,
                                          prior_ensemble)
from unisafe_jax.world_model.train import init_train_state, make_train_chunk, train_world_model
from unisafe_jax.world_model.api import WorldModel, evaluate_model, fit, fit_seeds, learning_curve

__all__ = [
    "TrainConfig", "WorldModelConfig", "feat_dim", "obs_spec_from_trajectories", "stoch_dim", "train_preset",
    "world_model_preset", "load_world_model", "encode_trajectories", "evaluate_world_model", "open_loop_frames",
    "decode", "encode", "failure_class_weights", "failure_logit", "failure_margin", "init_world_model",
    "obs_step", "observe", "world_model_loss", "RSSMState", "get_feat", "imagine", "img_step", "initial_state",
    "kl_divergence", "prior_ensemble", "init_train_state", "make_train_chunk", "train_world_model",
    "WorldModel", "fit", "fit_seeds", "evaluate_model", "learning_curve",
]
