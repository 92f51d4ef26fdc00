"""Recurrent state-space model (DreamerV3 RSSM): prior, posterior, observe and imagine.

State ``z = (stoch, deter)``; ``feat = [stoch, deter]`` of size ``S + D``. Transition
``deter' = GRU([stoch, a] -> hidden, deter)``, prior ``p(stoch' | deter')``; posterior
``q(stoch | deter, embed(o))``. Every function is pure, batch-first (any leading dims), and
jit / vmap-able; the ``params`` pytree comes from :func:`unisafe_jax.world_model.init_world_model`.

With ``config.ensemble_heads = K > 0`` (EnsembleRSSM baseline) the prior has K heads sharing the
GRU; a single step uses one member (random from ``key`` unless ``member`` is given; training
draws one member per step) and :func:`prior_ensemble` returns all K prior distributions.
"""

from __future__ import annotations

from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp

from unisafe_jax.world_model.config import WorldModelConfig, stoch_dim
from unisafe_jax.world_model.networks import DenseNormAct, NormGRU, StatsHead


@flax.struct.dataclass
class RSSMState:
    """deter (..., D); stoch (..., S) flattened sample; distribution statistics:
    Gaussian: mean, std (..., S) and logits (..., 0); categorical: logits (..., S) (unimixed log
    probabilities, groups x classes flattened) and mean, std (..., 0)."""

    deter: jax.Array
    stoch: jax.Array
    mean: jax.Array
    std: jax.Array
    logits: jax.Array

    @property
    def shape(self) -> tuple[int, ...]:
        return self.deter.shape[:-1]


def _dtype(config: WorldModelConfig):
    """Compute dtype of the RSSM's dense layers (``config.compute_dtype``; statistics, KL and the
    recurrent state stay float32)."""
    return jnp.bfloat16 if config.compute_dtype == "bfloat16" else jnp.float32


def num_heads(config: WorldModelConfig) -> int:
    return max(1, config.ensemble_heads)


def initial_state(config: WorldModelConfig, batch_shape=()) -> RSSMState:
    """All-zero state (deter, stoch, statistics) of leading shape ``batch_shape``."""
    batch_shape = tuple(batch_shape) if not isinstance(batch_shape, int) else (batch_shape,)
    s = stoch_dim(config)
    g = 0 if config.discrete else s
    c = s if config.discrete else 0
    z = lambda n: jnp.zeros(batch_shape + (n,), jnp.float32)
    return RSSMState(deter=z(config.deter), stoch=z(s), mean=z(g), std=z(g), logits=z(c))


def get_feat(state: RSSMState) -> jax.Array:
    """(..., S + D) = concat[stoch, deter]."""
    return jnp.concatenate([state.stoch, state.deter], -1)


# --- distributions ---------------------------------------------------------------------------

def _stats(config: WorldModelConfig, raw: jax.Array) -> dict:
    if config.discrete:
        logits = raw.reshape(raw.shape[:-1] + (config.stoch, config.discrete))
        probs = jax.nn.softmax(logits, -1)
        probs = (1.0 - config.unimix) * probs + config.unimix / config.discrete
        return {"logits": jnp.log(probs).reshape(raw.shape)}
    mean, std = jnp.split(raw, 2, -1)
    std = 2.0 * jax.nn.sigmoid(std / 2.0) + config.min_std
    return {"mean": mean, "std": std}


def _sample(config: WorldModelConfig, stats: dict, key, sample: bool) -> jax.Array:
    if config.discrete:
        logits = stats["logits"].reshape(stats["logits"].shape[:-1] + (config.stoch, config.discrete))
        probs = jnp.exp(logits)
        if sample:
            idx = jax.random.categorical(key, logits, -1)
        else:
            idx = jnp.argmax(logits, -1)
        onehot = jax.nn.one_hot(idx, config.discrete, dtype=probs.dtype)
        onehot = onehot + probs - jax.lax.stop_gradient(probs)  # straight-through gradients
        return onehot.reshape(stats["logits"].shape)
    mean, std = stats["mean"], stats["std"]
    if not sample:
        return mean
    return mean + std * jax.random.normal(key, mean.shape, mean.dtype)


def _make_state(config: WorldModelConfig, deter, stats, stoch) -> RSSMState:
    empty = jnp.zeros(deter.shape[:-1] + (0,), jnp.float32)
    if config.discrete:
        return RSSMState(deter=deter, stoch=stoch, mean=empty, std=empty, logits=stats["logits"])
    return RSSMState(deter=deter, stoch=stoch, mean=stats["mean"], std=stats["std"], logits=empty)


def kl_divergence(config: WorldModelConfig, post: RSSMState, prior: RSSMState) -> jax.Array:
    """KL(post || prior) summed over the stochastic dims (and categorical groups): (...)."""
    if config.discrete:
        shape = post.logits.shape[:-1] + (config.stoch, config.discrete)
        lq, lp = post.logits.reshape(shape), prior.logits.reshape(shape)
        return jnp.sum(jnp.exp(lq) * (lq - lp), (-2, -1))
    var_ratio = (post.std / prior.std) ** 2
    t = ((post.mean - prior.mean) / prior.std) ** 2
    return 0.5 * jnp.sum(var_ratio + t - 1.0 - jnp.log(var_ratio), -1)


def stop_gradient_state(state: RSSMState) -> RSSMState:
    return jax.tree_util.tree_map(jax.lax.stop_gradient, state)


# --- one step --------------------------------------------------------------------------------

def _member_params(params, config: WorldModelConfig, key, member):
    k = num_heads(config)
    if member is None:
        member = jax.random.randint(key, (), 0, k) if k > 1 else 0
    return jax.tree_util.tree_map(lambda p: p[member], params["img_out"])


def _deter_step(params, config: WorldModelConfig, state: RSSMState, action) -> jax.Array:
    x = jnp.concatenate([state.stoch, action.astype(jnp.float32)], -1)
    dt = _dtype(config)
    x = DenseNormAct(config.hidden, dt).apply({"params": params["img_in"]}, x)
    return NormGRU(config.deter, dt).apply({"params": params["gru"]}, x.astype(jnp.float32), state.deter)


def _stats_out(config: WorldModelConfig) -> int:
    return stoch_dim(config) if config.discrete else 2 * config.stoch


def img_step(params, config: WorldModelConfig, state: RSSMState, action, key, sample: bool = True,
             member=None) -> RSSMState:
    """Prior ``p(z' | z, a)``: state (...), action (..., A) -> prior state (...)."""
    if config.ensemble_heads > 1 and member is None:
        k_member, k_sample = jax.random.split(key)
    else:
        k_member, k_sample = key, key
    deter = _deter_step(params, config, state, action)
    head = _member_params(params, config, k_member, member)
    raw = StatsHead(config.hidden, _stats_out(config), _dtype(config)).apply({"params": head}, deter)
    stats = _stats(config, raw)
    return _make_state(config, deter, stats, _sample(config, stats, k_sample, sample))


def _reset(config, prev_state, prev_action, is_first):
    first = jnp.asarray(is_first, bool)[..., None]
    init = initial_state(config, prev_state.shape)
    prev_state = jax.tree_util.tree_map(lambda i, s: jnp.where(first, i, s), init, prev_state)
    prev_action = jnp.where(first, 0.0, prev_action.astype(jnp.float32))
    return prev_state, prev_action


def obs_step_embed(params, config: WorldModelConfig, prev_state: RSSMState, prev_action, embed,
                   is_first, key, sample: bool = True, member=None) -> tuple[RSSMState, RSSMState]:
    """Posterior step from an embedding (..., E). Resets state and action to zero where is_first.

    The returned prior's ``stoch`` is its mean (Gaussian) / mode (categorical): only its statistics
    enter the loss, and not sampling it saves a random draw per step."""
    k_prior, k_post = jax.random.split(key) if config.ensemble_heads > 1 and member is None else (key, key)
    prev_state, prev_action = _reset(config, prev_state, prev_action, is_first)
    prior = img_step(params, config, prev_state, prev_action, k_prior, False, member)
    x = jnp.concatenate([prior.deter, embed.astype(jnp.float32)], -1)
    raw = StatsHead(config.hidden, _stats_out(config), _dtype(config)).apply({"params": params["obs_out"]}, x)
    stats = _stats(config, raw)
    post = _make_state(config, prior.deter, stats, _sample(config, stats, k_post, sample))
    return post, prior


def observe_embed(params, config: WorldModelConfig, embed, action, is_first, key, sample: bool = True,
                  member=None, start: RSSMState | None = None) -> tuple[RSSMState, RSSMState]:
    """``lax.scan`` of :func:`obs_step_embed` over time. embed (B, T, E), action (B, T, A) with
    action[:, t] taken after obs[:, t] (so step t uses action[:, t-1]), is_first (B, T)."""
    b, t = embed.shape[:2]
    prev_action = jnp.concatenate([jnp.zeros_like(action[:, :1]), action[:, :-1]], 1)
    state = initial_state(config, (b,)) if start is None else start
    keys = jax.random.split(key, t)
    tm = lambda x: jnp.swapaxes(x, 0, 1)

    def step(carry, inp):
        a, e, f, k = inp
        post, prior = obs_step_embed(params, config, carry, a, e, f, k, sample, member)
        return post, (post, prior)

    _, (post, prior) = jax.lax.scan(step, state, (tm(prev_action.astype(jnp.float32)), tm(embed),
                                                  tm(jnp.asarray(is_first, bool)), keys),
                                    unroll=max(1, min(int(config.scan_unroll), t)))
    bm = lambda s: jax.tree_util.tree_map(tm, s)
    return bm(post), bm(prior)


def imagine(params, config: WorldModelConfig, start: RSSMState, key, actions=None,
            policy: Callable | None = None, horizon: int | None = None, sample: bool = True,
            member=None) -> tuple[RSSMState, jax.Array]:
    """Open-loop (``actions`` (B, H, A)) or closed-loop (``policy(feat (B, F), key) -> (B, A)``)
    imagination from ``start`` (B,). Returns ``states`` (B, H) with ``states[:, h]`` the prior after
    applying ``actions[:, h]`` to ``states[:, h-1]`` (``states[:, -1] := start``), and the actions."""
    if (actions is None) == (policy is None):
        raise ValueError("imagine needs exactly one of `actions` (B, H, A) or `policy`")
    if actions is not None:
        if actions.ndim != 3 or actions.shape[-1] != config.action_dim:
            raise ValueError(f"actions must be (B, H, A={config.action_dim}), got {actions.shape}")
        horizon = actions.shape[1] if horizon is None else horizon
        if horizon != actions.shape[1]:
            raise ValueError(f"horizon {horizon} != actions.shape[1] {actions.shape[1]}")
    elif horizon is None:
        raise ValueError("imagine with a policy needs `horizon`")
    keys = jax.random.split(key, horizon)

    def step(state, inp):
        k, a = inp
        k_pol, k_img = jax.random.split(k)
        if a is None:
            a = policy(get_feat(state), k_pol)
        nxt = img_step(params, config, state, a, k_img, sample, member)
        return nxt, (nxt, a)

    xs = (keys, None if actions is None else jnp.swapaxes(actions, 0, 1))
    _, (states, acts) = jax.lax.scan(step, start, xs, length=horizon)
    tm = lambda x: jnp.swapaxes(x, 0, 1)
    return jax.tree_util.tree_map(tm, states), tm(acts)


def prior_ensemble(params, config: WorldModelConfig, state: RSSMState, action) -> tuple[jax.Array, jax.Array]:
    """All K prior heads at ``(state, action)``: mean, std (K, ..., S).

    Gaussian: the heads' means and stds. Categorical: per-class probabilities and their Bernoulli
    std sqrt(p (1 - p)) (flattened groups x classes). Requires ``config.ensemble_heads > 0``."""
    if config.ensemble_heads <= 0:
        raise ValueError("prior_ensemble needs config.ensemble_heads > 0 (EnsembleRSSM)")
    deter = _deter_step(params, config, state, action)
    head = StatsHead(config.hidden, _stats_out(config))

    def one(p):
        stats = _stats(config, head.apply({"params": p}, deter))
        if config.discrete:
            probs = jnp.exp(stats["logits"])
            return probs, jnp.sqrt(probs * (1.0 - probs))
        return stats["mean"], stats["std"]

    return jax.vmap(one)(params["img_out"])
