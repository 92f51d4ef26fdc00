"""World model = encoder + RSSM + decoder + failure-margin head; parameters and loss.

``params`` is a plain dict pytree: ``encoder``, ``decoder``, ``failure``, ``img_in``, ``gru``,
``img_out`` (prior heads stacked on a leading axis of size max(1, ensemble_heads)), ``obs_out``.

Failure margin: the head outputs the log-odds ``logit`` that the step is *safe*;
``failure_margin = tanh(logit / 2) = 2 p_safe - 1`` in [-1, 1], so ``margin < 0`` <=>
``p_safe < 0.5`` <=> predicted failure.

Loss (DreamerV3, masked mean over valid steps):
``image_scale * sum_pixels (x_hat - x)^2 + vector_scale * sum_dims (x_hat - symlog x)^2
 + failure_scale * w[y] BCE(logit, y) + dyn_scale * max(free, KL(sg q || p))
 + rep_scale * max(free, KL(q || sg p))``. Class imbalance: ``w`` gives each class half the
total weight over the training data (``failure_class_weights``), the rare class capped at
``failure_max_weight``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.world_model import rssm
from unisafe_jax.world_model.config import WorldModelConfig, conv_impl, stoch_dim
from unisafe_jax.world_model.networks import MLP, DenseNormAct, MultiDecoder, MultiEncoder, NormGRU, StatsHead, symlog
from unisafe_jax.world_model.rssm import RSSMState, get_feat


def _dtype(config: WorldModelConfig):
    return jnp.bfloat16 if config.compute_dtype == "bfloat16" else jnp.float32


def encoder_module(config: WorldModelConfig) -> MultiEncoder:
    """The (unbound) Flax encoder of ``config``: observation dict (..., per-key shape) -> embedding (..., E).
    :func:`encode` applies it with a world model's parameters; a caller may compose it with fresh ones."""
    return MultiEncoder(config.image_keys, config.vector_keys, config.cnn_depth, config.cnn_kernel,
                        config.cnn_min_res, config.mlp_layers, config.mlp_units, _dtype(config), conv_impl(config))


def _decoder(config: WorldModelConfig) -> MultiDecoder:
    dims = tuple(config.shape_of(k)[0] for k in config.vector_keys)
    return MultiDecoder(config.image_keys, config.vector_keys, dims, config.image_size, config.cnn_depth,
                        config.cnn_kernel, config.cnn_min_res, config.mlp_layers, config.mlp_units,
                        _dtype(config), conv_impl(config))


def _failure(config: WorldModelConfig) -> MLP:
    return MLP(config.failure_layers, config.failure_units, out=1)


def dummy_obs(config: WorldModelConfig, batch_shape=(1,)) -> dict:
    """Zero observations of leading shape ``batch_shape`` matching ``config.obs_spec``."""
    return {k: jnp.zeros(tuple(batch_shape) + tuple(s), d) for k, s, d in config.obs_spec}


def init_world_model(config: WorldModelConfig, key) -> dict:
    """Random parameters (float32) for ``config`` (jitted; one compilation per config)."""
    return _init_world_model(config, key)


@partial(jax.jit, static_argnums=0)
def _init_world_model(config: WorldModelConfig, key) -> dict:
    # Initialisers draw from an RBG key derived from ``key``: XLA compiles RngBitGenerator ~5x
    # faster than the dozens of threefry hashes (seconds vs tens of seconds on a CPU). Same seed,
    # same backend -> same params.
    key = jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")
    keys = jax.random.split(key, 8)
    enc = encoder_module(config)
    enc_params = enc.init(keys[0], dummy_obs(config))["params"]
    embed_dim = jax.eval_shape(lambda p: enc.apply({"params": p}, dummy_obs(config)), enc_params).shape[-1]
    s, f = stoch_dim(config), stoch_dim(config) + config.deter
    zeros = lambda n: jnp.zeros((1, n), jnp.float32)
    stats_out = s if config.discrete else 2 * config.stoch
    head = StatsHead(config.hidden, stats_out)
    k_heads = jax.random.split(keys[5], rssm.num_heads(config))
    return {
        "encoder": enc_params,
        "decoder": _decoder(config).init(keys[1], zeros(f))["params"],
        "failure": _failure(config).init(keys[2], zeros(f))["params"],
        "img_in": DenseNormAct(config.hidden).init(keys[3], zeros(s + config.action_dim))["params"],
        "gru": NormGRU(config.deter).init(keys[4], zeros(config.hidden), zeros(config.deter))["params"],
        "img_out": jax.vmap(lambda k: head.init(k, zeros(config.deter))["params"])(k_heads),
        "obs_out": head.init(keys[6], zeros(config.deter + embed_dim))["params"],
    }


def check_obs(config: WorldModelConfig, obs: dict, lead: int, where: str = "obs") -> None:
    """Static shape / dtype check of an observation dict with ``lead`` leading dims."""
    for k, shape, dtype in config.obs_spec:
        if k not in obs:
            raise ValueError(f"{where}: missing observation {k!r} (have {sorted(obs)})")
        v = obs[k]
        if tuple(v.shape[lead:]) != tuple(shape):
            raise ValueError(f"{where}[{k!r}]: expected trailing shape {tuple(shape)}, got {tuple(v.shape)}")
        if jnp.dtype(v.dtype) != jnp.dtype(dtype):
            raise ValueError(f"{where}[{k!r}]: expected dtype {dtype}, got {v.dtype}")


def encode(params, config: WorldModelConfig, obs: dict) -> jax.Array:
    """Observation dict (..., per-key shape) -> embedding (..., E)."""
    return encoder_module(config).apply({"params": params["encoder"]}, obs)


def decode(params, config: WorldModelConfig, feat) -> dict:
    """feat (..., F) -> reconstructions: images float32 (..., H, W, 3) in [0, 1] units (mean of a
    unit Gaussian, not clipped), vectors float32 (..., D) in the original units."""
    return _decoder(config).apply({"params": params["decoder"]}, feat)


def failure_logit(params, config: WorldModelConfig, feat) -> jax.Array:
    """(...,) log-odds that the latent is safe."""
    return _failure(config).apply({"params": params["failure"]}, feat)[..., 0]


def failure_margin(params, config: WorldModelConfig, feat) -> jax.Array:
    """ℓ_z(z) = tanh(logit / 2) = 2 p_safe - 1 in [-1, 1]; negative <=> predicted failure."""
    return jnp.tanh(0.5 * failure_logit(params, config, feat))


def obs_step(params, config: WorldModelConfig, prev_state: RSSMState, prev_action, obs_t: dict, is_first_t,
             key, sample: bool = True) -> tuple[RSSMState, RSSMState]:
    """One filtering step: (prev_state (B,), prev_action (B, A), obs_t dict (B, ...), is_first_t (B,))
    -> (posterior, prior) at t. Where is_first_t the previous state and action are zeroed."""
    embed = encode(params, config, obs_t)
    return rssm.obs_step_embed(params, config, prev_state, prev_action, embed, is_first_t, key, sample)


def observe(params, config: WorldModelConfig, obs: dict, action, is_first, key, sample: bool = True,
            member=None) -> tuple[RSSMState, RSSMState]:
    """Posterior and prior states (B, T) of sequences obs (B, T, ...), action (B, T, A), is_first (B, T)."""
    embed = encode(params, config, obs)
    return rssm.observe_embed(params, config, embed, action, is_first, key, sample, member)


# --- loss ------------------------------------------------------------------------------------

def failure_class_weights(config: WorldModelConfig, label, mask=None) -> np.ndarray:
    """(2,) float32 weights [w_failure, w_safe] from labels (+1 safe / -1 failure) on valid steps.

    ``balanced``: w_c = 0.5 / freq_c (each class carries half the weight; mean weight 1), the larger
    capped at ``failure_max_weight``; ``none``: [1, 1]. A class absent from the data gets weight 1."""
    label = np.asarray(label)
    valid = label != 0 if mask is None else np.asarray(mask, bool)
    y = label[valid]
    if config.failure_weighting == "none" or y.size == 0:
        return np.ones(2, np.float32)
    freq = np.array([np.mean(y < 0), np.mean(y > 0)])
    w = np.where(freq > 0, 0.5 / np.maximum(freq, 1e-12), 1.0)
    return np.minimum(w, config.failure_max_weight).astype(np.float32)


def _masked_mean(x, mask):
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def _shift(x, j: int):
    """x (B, T, ...) -> x[:, t + j] at position t; past the end the last step repeats (finite
    statistics there: a masked KL of zero-std padding would still poison the gradients with NaN)."""
    if j == 0:
        return x
    pad = jnp.repeat(x[:, -1:], j, 1)
    return jnp.concatenate([x[:, j:], pad], 1)


def overshooting_kl(params, config: WorldModelConfig, post: RSSMState, action, mask, key, member=None,
                    sample: bool = True):
    """Latent overshooting term (``config.overshoot = K > 1``), a scalar.

    From the posterior at every window step t, imagine j = 1..K steps open loop with the true actions
    ``action[:, t .. t+j-1]`` (prior samples, as imagination samples) and score
    ``max(free, KL(sg(post_{t+j}) || prior_j))`` for j = 2..K (j = 1 is the one-step KL already in the
    loss), masked where ``t + j`` is past the window or the episode, mean over valid (t, j); ``sample``
    False: the priors' means (for tests). Windows
    never cross episodes (``sampler``), so no episode boundary lies inside a window."""
    k_max = int(config.overshoot)
    b, t = mask.shape
    flat = lambda x: x.reshape((b * t,) + x.shape[2:])
    state = jax.tree_util.tree_map(flat, post)
    target = rssm.stop_gradient_state(post)
    total, count = 0.0, 0.0
    keys = jax.random.split(key, k_max)
    for j in range(1, k_max + 1):
        a = flat(_shift(action.astype(jnp.float32), j - 1))
        state = rssm.img_step(params, config, state, a, keys[j - 1], sample, member)
        if j < 2:
            continue
        tgt = jax.tree_util.tree_map(lambda x: flat(_shift(x, j)), target)
        past_end = jnp.concatenate([mask[:, j:], jnp.zeros_like(mask[:, :j])], 1)   # 0 beyond the window
        valid = flat(past_end) * flat(mask)
        kl = jnp.maximum(rssm.kl_divergence(config, tgt, state), config.kl_free)
        total = total + jnp.sum(kl * valid)
        count = count + jnp.sum(valid)
    return total / jnp.maximum(count, 1.0)


def foreground_weights(config: WorldModelConfig, obs: dict, mask) -> dict:
    """Per-pixel image-loss weights ``1 + w |x - median_t x|`` (max over channels), ``w =
    config.image_foreground_weight``: the median over a window's valid frames is its static scene, so
    moving things get the weight. obs images (B, T, H, W, 3) uint8, mask (B, T) -> {key: (B, T, H, W)};
    empty when the weight is 0. Padded steps take the window's first frame (they must not vote)."""
    w = config.image_foreground_weight
    if not w:
        return {}
    out = {}
    valid = mask.astype(bool)[..., None, None, None]
    for k in config.image_keys:
        x = obs[k].astype(jnp.float32) / 255.0
        x = jnp.where(valid, x, x[:, :1])
        bg = jnp.median(x, axis=1, keepdims=True)
        out[k] = 1.0 + w * jnp.max(jnp.abs(x - bg), -1)
    return out


def _recon_error(config: WorldModelConfig, recon: dict, obs: dict, weights: dict | None = None):
    """Per-step reconstruction errors: images sum over pixels of (weighted) squared error in [0, 1]
    units, vectors sum over dims of symlog squared error -> ({key: (...)}, image total (...))."""
    errs, img = {}, 0.0
    for k in config.image_keys:
        sq = jnp.sum((recon[k] - obs[k].astype(jnp.float32) / 255.0) ** 2, -1)
        if weights and k in weights:
            sq = sq * weights[k]
        errs[k] = jnp.sum(sq, (-2, -1))
        img = img + errs[k]
    for k in config.vector_keys:
        errs[k] = jnp.sum((symlog(recon[k]) - symlog(obs[k])) ** 2, -1)
    return errs, img


def open_loop_loss(params, config: WorldModelConfig, post: RSSMState, batch: dict, key, member=None,
                   weights: dict | None = None):
    """Open-loop reconstruction term (``config.open_loop = c > 0``), a scalar: imagine from the
    posterior at window step c with the true actions ``action[:, c:-1]`` (prior samples), decode, and
    score ``image_scale * image error + vector_scale * vector error`` against ``obs[:, c+1:]`` on
    valid steps. Needs windows longer than c + 1 steps."""
    c = int(config.open_loop)
    t = batch["mask"].shape[1]
    if t <= c + 1:
        raise ValueError(f"open_loop={c} needs training windows of more than {c + 1} steps, got {t}")
    start = jax.tree_util.tree_map(lambda x: x[:, c], post)
    states, _ = rssm.imagine(params, config, start, key, actions=batch["action"][:, c:t - 1].astype(jnp.float32),
                             sample=True, member=member)
    recon = decode(params, config, get_feat(states))
    future = {k: v[:, c + 1:] for k, v in batch["obs"].items()}
    errs, img = _recon_error(config, recon, future, {k: v[:, c + 1:] for k, v in (weights or {}).items()})
    mask = batch["mask"][:, c + 1:].astype(jnp.float32)
    total = config.image_scale * _masked_mean(img, mask) if config.image_keys else 0.0
    for k in config.vector_keys:
        total = total + config.vector_scale * _masked_mean(errs[k], mask)
    return total


def world_model_loss(params, config: WorldModelConfig, batch: dict, key, class_weights, member=None):
    """Scalar loss and metrics on a batch: ``obs`` dict (B, T, ...), ``action`` (B, T, A),
    ``is_first`` (B, T) bool, ``label`` (B, T) int, ``mask`` (B, T) float (1 on valid steps)."""
    mask = batch["mask"].astype(jnp.float32)
    obs = batch["obs"]
    post, prior = observe(params, config, obs, batch["action"], batch["is_first"], key, True, member)
    feat = get_feat(post)
    recon = decode(params, config, feat)
    metrics = {}
    total = 0.0
    fg = foreground_weights(config, obs, mask)
    errs, img_err = _recon_error(config, recon, obs, fg)
    for k in config.image_keys:
        metrics[f"recon_{k}"] = _masked_mean(errs[k], mask)
    if config.image_keys:
        total = total + config.image_scale * _masked_mean(img_err, mask)
    for k in config.vector_keys:
        metrics[f"recon_{k}"] = _masked_mean(errs[k], mask)
        total = total + config.vector_scale * metrics[f"recon_{k}"]
    head_in = feat if config.failure_grad_to_model else jax.lax.stop_gradient(feat)
    logit = failure_logit(params, config, head_in)
    safe = (batch["label"] > 0).astype(jnp.float32)
    bce = jnp.logaddexp(0.0, logit) - safe * logit  # -log sigmoid(logit) if safe else -log(1 - .)
    w = jnp.where(safe > 0, class_weights[1], class_weights[0])
    fmask = mask * (batch["label"] != 0)
    metrics["failure_loss"] = _masked_mean(w * bce, fmask)  # mean weight over the data is 1
    total = total + config.failure_scale * metrics["failure_loss"]
    sg = rssm.stop_gradient_state
    kl = rssm.kl_divergence(config, post, prior)
    dyn = jnp.maximum(rssm.kl_divergence(config, sg(post), prior), config.kl_free)
    rep = jnp.maximum(rssm.kl_divergence(config, post, sg(prior)), config.kl_free)
    total = total + config.kl_dyn_scale * _masked_mean(dyn, mask) + config.kl_rep_scale * _masked_mean(rep, mask)
    if config.open_loop > 0:
        metrics["open_loop_recon"] = open_loop_loss(params, config, post, batch, jax.random.fold_in(key, 19), member,
                                                    fg)
        total = total + config.open_loop_scale * metrics["open_loop_recon"]
    if config.overshoot > 1:
        metrics["overshoot_kl"] = overshooting_kl(params, config, post, batch["action"], mask,
                                                  jax.random.fold_in(key, 17), member)
        total = total + config.kl_dyn_scale * config.overshoot_scale * metrics["overshoot_kl"]
    pred_safe = logit > 0
    metrics.update(
        kl=_masked_mean(kl, mask),
        failure_acc=_masked_mean((pred_safe == (safe > 0)).astype(jnp.float32), fmask),
        failure_frac=_masked_mean(1.0 - safe, fmask),
        loss=total,
    )
    return total, metrics
