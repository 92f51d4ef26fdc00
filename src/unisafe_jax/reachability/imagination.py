"""Latent imagination environment: world-model prior + transition uncertainty + augmented margin.

Builds an :class:`~env.ImaginationEnv` whose rollouts live in the world model's latent space:

* **reset**: latents drawn uniformly from a start pool (:class:`StartPool`) -- posterior states of
  encoded dataset windows (:func:`pool_from_encoded`) or of rendered random states encoded with
  history (:func:`pool_from_sequences`, the Dubins recipe);
* **step**: ``u = D(z, a)`` (any uncertainty method), ``z' ~ p(z' | z, a)`` (``img_step``),
  ``l_z = failure_margin(feat')``, margin ``l~ = min(l_z, kappa g((eps - u) / s))`` (variant-dependent;
  ``s`` the method's score scale, ``g`` the OOD form: :func:`~bellman.augmented_margin`);
* value-network input ``obs = feat = [stoch, deter]``.

Optional privileged state (Dubins only): the pool carries the true state of each start latent,
the env advances it with ``priv_step`` alongside the imagination, and ``priv_mask(s)`` (True where
the OOD term applies, e.g. ``in_box``) switches the OOD penalty off outside the box -- the paper's
rule. ``priv_terminal(s)`` ends rollouts: on Dubins, leaving the box is terminal with the safe
margin ``MarginSpec.terminal_margin`` (+1, the authors' ``g_x = 1`` out of bounds), so imagination
never continues on hallucinated latents outside the data.

Uncertainty plugs in as a PURE function ``u_apply(u_params, z (B, F), a (B, A)) -> (B,)`` with its
parameters traced (not closed over: ensembles are tens of MB); :func:`uncertainty_apply` builds one
from ``unisafe_jax.uncertainty`` method names.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from unisafe_jax.reachability.bellman import augmented_margin
from unisafe_jax.reachability.env import ImaginationEnv


@struct.dataclass
class StartPool:
    stoch: jax.Array               # (N, S)
    deter: jax.Array               # (N, D)
    priv: jax.Array | None = None  # (N, P) true states, optional
    action: jax.Array | None = None  # (N, A) the data's action at each start (held dims: latent_env action_dims)


@struct.dataclass
class LatentEnvParams:
    wm_params: Any
    u_params: Any
    pool: StartPool
    epsilon: jax.Array             # () calibrated OOD threshold
    kappa: jax.Array               # () size of the OOD term
    scale: jax.Array               # () score scale s of the uncertainty method (bellman.score_scale)
    start_epsilon: jax.Array | None = None   # () threshold of a rollout's first transition (None: epsilon)


@dataclasses.dataclass(frozen=True)
class MarginSpec:
    """Which terms enter the margin: ``min(l_z if use_lz, kappa g((eps - u) / s) if use_ood)``.

    ood_form: ``g`` (bellman.OOD_FORMS). terminal_margin: margin of a transition that
    ``priv_terminal`` ends (None: the computed margin)."""
    use_lz: bool = True
    use_ood: bool = True
    ood_form: str = "saturating"
    terminal_margin: float | None = 1.0

    def __post_init__(self):
        from unisafe_jax.reachability.bellman import OOD_FORMS

        if self.ood_form not in OOD_FORMS:
            raise ValueError(f"MarginSpec.ood_form must be one of {OOD_FORMS}, got {self.ood_form!r}")


def sample_starts(pool: StartPool, key, batch: int) -> dict:
    """``batch`` start latents drawn uniformly from ``pool``: {"stoch", "deter"[, "priv"]} (B, ...).
    Only (stoch, deter) are carried: img_step needs nothing else (and orbax rejects the zero-size
    statistics fields of a Gaussian RSSMState)."""
    idx = jax.random.randint(key, (batch,), 0, pool.deter.shape[0])
    inner = {"stoch": pool.stoch[idx], "deter": pool.deter[idx]}
    if pool.priv is not None:
        inner["priv"] = pool.priv[idx]
    if pool.action is not None:
        inner["action"] = pool.action[idx]
    return inner


def latent_feat(inner: dict) -> jax.Array:
    """The value-network input of a latent env state: ``feat = [stoch, deter]`` (B, F)."""
    return jnp.concatenate([inner["stoch"], inner["deter"]], -1)


def uncertainty_apply(method: str, config: Any) -> Callable:
    """Pure ``(u_params, z, a) -> (B,)`` for an ``unisafe_jax.uncertainty`` method (params traced)."""
    from unisafe_jax.uncertainty import uncertainty_pure

    return uncertainty_pure(method, config)


def pool_from_encoded(encoded: dict, valid_mask, priv=None, action=None) -> StartPool:
    """Start pool from ``world_model.encode_trajectories`` output (stoch (N, T, S), deter (N, T, D))
    restricted to valid steps (``valid_mask`` (N, T) bool); ``priv`` (N, T, P) optional; ``action``
    (N, T, A) optional: the data's action at each step (what :func:`latent_env` holds in the action
    dimensions the solver does not set)."""
    m = np.asarray(valid_mask, bool)
    if m.shape != np.asarray(encoded["deter"]).shape[:2]:
        raise ValueError(f"valid_mask {m.shape} does not match encoded latents {np.asarray(encoded['deter']).shape[:2]}")
    if not m.any():
        raise ValueError("pool_from_encoded: no valid steps")
    stoch = jnp.asarray(np.asarray(encoded["stoch"])[m], jnp.float32)
    deter = jnp.asarray(np.asarray(encoded["deter"])[m], jnp.float32)
    if not (np.isfinite(np.asarray(stoch)).all() and np.isfinite(np.asarray(deter)).all()):
        raise ValueError("pool_from_encoded: encoded latents contain NaN or inf")
    p = None if priv is None else jnp.asarray(np.asarray(priv)[m], jnp.float32)
    a = None if action is None else jnp.asarray(np.asarray(action)[m], jnp.float32)
    return StartPool(stoch=stoch, deter=deter, priv=p, action=a)


def pool_from_sequences(wm_params, wm_config, obs: dict, action, key, priv=None, sample: bool = True) -> StartPool:
    """Posterior at the LAST step of short observation sequences (obs (N, T, ...), action (N, T, A),
    ``action[:, t]`` taken after ``obs[:, t]``): e.g. rendered random Dubins states with one step of
    history. ``priv`` (N, P): true state at the last step."""
    from unisafe_jax.world_model import observe

    n, t = np.asarray(action).shape[:2]
    is_first = jnp.zeros((n, t), bool).at[:, 0].set(True)
    post, _ = jax.jit(lambda o, a, f, k: observe(wm_params, wm_config, o, a, f, k, sample))(obs, action, is_first, key)
    return StartPool(stoch=post.stoch[:, -1], deter=post.deter[:, -1],
                     priv=None if priv is None else jnp.asarray(priv, jnp.float32))


def latent_env(wm_params, wm_config, u_apply: Callable, u_params, pool: StartPool, epsilon: float,
               kappa: float = 1.0, margin: MarginSpec = MarginSpec(), horizon: int = 20,
               discrete_actions: jax.Array | None = None, priv_step: Callable | None = None,
               priv_mask: Callable | None = None, priv_terminal: Callable | None = None,
               sample: bool = True, score_scale: float = 1.0, time_limit: str = "terminal",
               action_dims: int | None = None, start_epsilon: float | None = None) -> ImaginationEnv:
    """Latent imagination env (see the module docstring).

    discrete_actions: (nA, A) world-model action vectors of a discrete action set (e.g. one-hot):
    solver actions are indices into it. None: continuous solver actions (B, A) in [-1, 1] are fed to
    the world model as they are. priv_step(priv (B, P), action) -> priv'; priv_mask(priv) -> (B,) bool
    (True: OOD term applies); priv_terminal(priv) -> (B,) bool (ends the rollout with
    ``margin.terminal_margin``). score_scale: the uncertainty method's ``s`` (> 0). time_limit:
    ``"terminal"`` (the horizon ends the imagined episode) or ``"bootstrap"`` (:mod:`~env`).
    action_dims (continuous only): the solver sets the first ``action_dims`` world-model action
    dimensions, the rest are held at the start's data action (``pool.action``; the block task: a
    6-D end-effector fallback, the task policy's gripper command held). None: all of them.
    sample: prior samples (True) or prior means (False) -- see :mod:`unisafe_jax.latent_kind`.
    start_epsilon: the threshold of each rollout's *first* transition, the one scored at a start of the
    pool (a posterior latent, what the runtime filter scores), while ``epsilon`` judges the imagined
    ones (prior latents): each latent kind against a threshold calibrated on that kind (opt-in, not
    the paper's; :mod:`unisafe_jax.latent_kind`). None: ``epsilon`` for every transition.
    """
    from unisafe_jax.world_model import failure_margin, get_feat, img_step, initial_state

    if (priv_step is None) != (pool.priv is None) or ((priv_mask or priv_terminal) and priv_step is None):
        raise ValueError("privileged tracking needs both pool.priv and priv_step (and priv_step for a mask/terminal)")
    if not (margin.use_lz or margin.use_ood):
        raise ValueError("MarginSpec must use l_z, the OOD term, or both")
    a_dim = int(wm_config.action_dim)
    acts = None if discrete_actions is None else jnp.asarray(discrete_actions, jnp.float32)
    if acts is not None and (acts.ndim != 2 or acts.shape[1] != a_dim):
        raise ValueError(f"discrete_actions must be (nA, {a_dim}), got {acts.shape}")
    if not float(score_scale) > 0:
        raise ValueError(f"score_scale must be > 0, got {score_scale}")
    if action_dims is not None:
        if acts is not None:
            raise ValueError("action_dims is for continuous actions (discrete_actions given)")
        if not 1 <= action_dims <= a_dim:
            raise ValueError(f"action_dims must be in [1, {a_dim}], got {action_dims}")
        if action_dims < a_dim and pool.action is None:
            raise ValueError(f"action_dims {action_dims} < the world model's {a_dim}: the start pool needs the data's "
                             "actions (pool_from_encoded(..., action=)) for the held dimensions")
    solver_dims = a_dim if action_dims is None else int(action_dims)
    if start_epsilon is not None and not np.isfinite(start_epsilon):
        raise ValueError(f"start_epsilon must be finite or None, got {start_epsilon}")
    params = LatentEnvParams(wm_params=wm_params, u_params=u_params, pool=pool,
                             epsilon=jnp.asarray(epsilon, jnp.float32), kappa=jnp.asarray(kappa, jnp.float32),
                             scale=jnp.asarray(score_scale, jnp.float32),
                             start_epsilon=None if start_epsilon is None else jnp.asarray(start_epsilon, jnp.float32))

    def to_state(stoch, deter):
        return initial_state(wm_config, stoch.shape[:1]).replace(stoch=stoch, deter=deter)

    def reset_fn(p: LatentEnvParams, key, batch):
        inner = sample_starts(p.pool, key, batch)
        if p.start_epsilon is not None:     # the next transition is scored at a start (a posterior latent)
            inner["first"] = jnp.ones((batch,), bool)
        return inner

    def obs_fn(p, inner):
        return latent_feat(inner)

    def step_fn(p: LatentEnvParams, inner, action, key):
        z = to_state(inner["stoch"], inner["deter"])
        a_vec = acts[action] if acts is not None else action.astype(jnp.float32)
        if acts is None and solver_dims < a_dim:
            a_vec = jnp.concatenate([a_vec, inner["action"][:, solver_dims:]], -1)
        feat = get_feat(z)
        u = u_apply(p.u_params, feat, a_vec)
        prior = img_step(p.wm_params, wm_config, z, a_vec, key, sample)
        l_z = failure_margin(p.wm_params, wm_config, get_feat(prior))
        new = {"stoch": prior.stoch, "deter": prior.deter}
        if "action" in inner:
            new["action"] = inner["action"]
        eps = p.epsilon
        if "first" in inner:
            eps = jnp.where(inner["first"], p.start_epsilon, p.epsilon)
            new["first"] = jnp.zeros_like(inner["first"])
        mask = None
        terminal = jnp.zeros(u.shape, bool)
        if "priv" in inner:
            new["priv"] = priv_step(inner["priv"], action)
            mask = None if priv_mask is None else priv_mask(new["priv"])
            terminal = terminal if priv_terminal is None else priv_terminal(new["priv"])
        if margin.use_ood:
            lz = l_z if margin.use_lz else jnp.ones_like(l_z)
            m = augmented_margin(lz, u, eps, p.kappa, mask, p.scale, margin.ood_form)
        else:
            m = l_z
        if margin.terminal_margin is not None:
            m = jnp.where(terminal, jnp.asarray(margin.terminal_margin, m.dtype), m)
        return new, m, terminal, {"u": u, "l_z": l_z}

    feat_dim = int(pool.stoch.shape[-1] + pool.deter.shape[-1])
    return ImaginationEnv(params=params, reset_fn=reset_fn, obs_fn=obs_fn, step_fn=step_fn, obs_dim=feat_dim,
                          horizon=horizon, num_actions=None if acts is None else int(acts.shape[0]),
                          action_dim=solver_dims if acts is None else None, time_limit=time_limit)


__all__ = ["StartPool", "LatentEnvParams", "MarginSpec", "sample_starts", "latent_feat", "uncertainty_apply",
           "pool_from_encoded",
           "pool_from_sequences", "latent_env"]
