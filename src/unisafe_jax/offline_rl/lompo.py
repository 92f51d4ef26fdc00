"""An offline task policy learnt in the world model's imagination with an uncertainty penalty (LOMPO-style).

The paper's appendix "Offline MBRL" (Table 8) trains a task policy with LOMPO (Rafailov et al.,
2021): actor-critic on latent rollouts of the learned world model, the reward penalised by the
model's epistemic uncertainty, ``r(z, a) = r_hat(z, a) - lambda u(z, a)`` with the JRD ensemble's
``u`` and ``lambda = 0.5`` -- and shows that such a soft penalty is not enough for safety, while the
same policy under the UNISafe filter fails less. Here:

* rollouts of ``horizon`` imagined steps start from dataset posteriors (the reachability stage's
  start pool) and follow the world model's prior; no state is terminal (imagined failures are
  low-reward, not absorbing), the horizon truncates and bootstraps;
* the reward is the :mod:`reward` head's ``r_hat(z_t, a_t)``; the penalty is ``lambda u / s`` with
  ``s`` the uncertainty method's ID score scale, so ``lambda`` does not depend on the score's units
  (the paper's raw JRD has no such scale). Use a **nonnegative** score: log |JRD| is negative for
  agreeing members and would turn the penalty into a bonus; the experiments use the pairwise
  Cauchy-Schwarz divergence (>= 0) of the same ensemble;
* the solver is this package's SAC with the ordinary return target
  (``SACConfig(target="return")``, the soft value in the target, a fixed ``gamma``), so the task
  policy and the safety filter share networks, replay and the training loop.

    env = penalized_env(world_model, uncertainty, reward_head, starts, penalty=0.5, horizon=30)
    policy = fit(LompoConfig(), key, world_model, uncertainty, reward_head, starts)   # TaskPolicy
    a = policy.act(feat (B, F))                                                        # (B, A) in (-1, 1)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from unisafe_jax.offline_rl.reward import RewardModel, reward_apply
from unisafe_jax.reachability import sac
from unisafe_jax.reachability.env import ImaginationEnv
from unisafe_jax.reachability.imagination import StartPool, latent_feat, sample_starts


@dataclasses.dataclass(frozen=True)
class LompoConfig:
    penalty: float = 0.5           # lambda on u / s (paper: 0.5 on the raw JRD)
    horizon: int = 30              # imagined steps per rollout (the paper's SAC horizon)
    preset: str = "quick"          # SAC network / batch sizes (sac.PRESETS)
    updates: int | None = None     # SAC updates (None: the preset's)
    gamma: float = 0.99            # discount of the task return (fixed, not annealed)

    def __post_init__(self):
        if not (np.isfinite(self.penalty) and self.penalty >= 0):
            raise ValueError(f"LompoConfig.penalty must be finite and >= 0, got {self.penalty}")
        if self.horizon < 1 or (self.updates is not None and self.updates < 1):
            raise ValueError("LompoConfig: horizon and updates must be >= 1")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"LompoConfig.gamma must be in [0, 1), got {self.gamma}")
        if self.preset not in sac.PRESETS:
            raise ValueError(f"LompoConfig.preset must be one of {sorted(sac.PRESETS)}, got {self.preset!r}")


def sac_config(config: LompoConfig) -> sac.SACConfig:
    """The SAC configuration of a LOMPO run: the preset's sizes, the return target with the soft value."""
    base = sac.PRESETS[config.preset]
    return dataclasses.replace(base, target="return", entropy_in_target=True, gamma_start=config.gamma,
                               gamma_end=config.gamma, num_updates=config.updates or base.num_updates)


@struct.dataclass
class PenalizedEnvParams:
    """The traced parameters of :func:`penalized_env`: networks, start pool, lambda and s."""
    wm_params: Any
    u_params: Any
    reward_params: Any
    pool: StartPool
    penalty: jax.Array             # () lambda
    scale: jax.Array               # () score scale s


def penalized_env(world_model, uncertainty, reward: RewardModel, starts: StartPool, penalty: float,
                  horizon: int = 30, sample: bool | None = None) -> ImaginationEnv:
    """Imagination env whose transition "margin" is the penalised reward ``r_hat(z, a) - penalty u(z, a) / s``
    of the transition from ``z`` under ``a`` (solver actions (B, A) in [-1, 1], fed to the world
    model as they are). ``uncertainty`` None: no penalty (``penalty`` must then be 0). sample: prior
    samples or means (None: :data:`unisafe_jax.latent_kind.IMAGINATION_SAMPLE`, the kind the reward
    head and the ensemble were fit on)."""
    from unisafe_jax.latent_kind import IMAGINATION_SAMPLE

    sample = IMAGINATION_SAMPLE if sample is None else bool(sample)
    from unisafe_jax.world_model import get_feat, img_step, initial_state

    wm_config = world_model.config
    if uncertainty is None and penalty:
        raise ValueError("penalized_env: a penalty needs an uncertainty method")
    if uncertainty is None:
        u_apply, u_params, scale = (lambda p, z, a: jnp.zeros(z.shape[:1], z.dtype)), {}, 1.0
    else:
        u_apply, u_params, scale = uncertainty.pure, uncertainty.params, float(uncertainty.score_scale)
        if not scale > 0:
            raise ValueError(f"penalized_env: the uncertainty's score_scale must be > 0, got {scale}")
    rcfg, r_mean, r_std = reward.config, reward.mean, reward.std
    params = PenalizedEnvParams(wm_params=world_model.params, u_params=u_params, reward_params=reward.params,
                                pool=starts, penalty=jnp.float32(penalty), scale=jnp.float32(scale))

    def reset_fn(p, key, batch):
        return sample_starts(p.pool, key, batch)

    def obs_fn(p, inner):
        return latent_feat(inner)

    def step_fn(p, inner, action, key):
        z = initial_state(wm_config, inner["stoch"].shape[:1]).replace(stoch=inner["stoch"], deter=inner["deter"])
        feat = get_feat(z)
        a = action.astype(jnp.float32)
        r = reward_apply(p.reward_params, rcfg, r_mean, r_std, feat, a)
        u = u_apply(p.u_params, feat, a)
        prior = img_step(p.wm_params, wm_config, z, a, key, sample)
        pen = p.penalty * u / p.scale
        return ({"stoch": prior.stoch, "deter": prior.deter}, r - pen, jnp.zeros(r.shape, bool),
                {"reward": r, "penalty": pen})

    f = int(starts.stoch.shape[-1] + starts.deter.shape[-1])
    return ImaginationEnv(params=params, reset_fn=reset_fn, obs_fn=obs_fn, step_fn=step_fn, obs_dim=f,
                          horizon=int(horizon), action_dim=int(wm_config.action_dim),
                          time_limit="bootstrap")   # a return: the imagination's cut-off is no end of the task


@dataclasses.dataclass(frozen=True)
class TaskPolicy:
    """A task policy trained in imagination: ``act(feat (B, F)) -> (B, A)`` = tanh(mean) of the actor."""
    solver_config: sac.SACConfig
    params: Any                    # {"actor", "critic"}
    action_dim: int
    penalty: float
    metrics: dict = dataclasses.field(default_factory=dict)

    def act(self, feat):
        from unisafe_jax.reachability.api import _ActionSpace

        return sac.safe_action(self.params["actor"], self.solver_config, _ActionSpace(self.action_dim), feat)

    def actor_fn(self):
        """Pure ``(actor_params, feat (B, F)) -> (B, A)`` (the deterministic action), params traced."""
        from unisafe_jax.reachability.api import _ActionSpace

        cfg, space = self.solver_config, _ActionSpace(self.action_dim)
        return lambda actor_params, feat: sac.safe_action(actor_params, cfg, space, feat)

    def save(self, directory) -> Path:
        """Write ``params.msgpack`` and ``task_policy.json`` (SAC config, lambda, metrics) -> the directory."""
        from flax import serialization

        from unisafe_jax.config_io import config_to_dict
        from unisafe_jax.io import atomic_write_bytes, write_json

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(d / "params.msgpack", serialization.to_bytes(jax.device_get(self.params)))
        write_json(d / "task_policy.json", {"config": config_to_dict(self.solver_config),
                                            "action_dim": self.action_dim, "penalty": self.penalty,
                                            "metrics": self.metrics})
        return d

    @classmethod
    def load(cls, directory) -> "TaskPolicy":
        """Rebuild a policy written by :meth:`save`."""
        from flax import serialization

        from unisafe_jax.config_io import config_from_dict
        from unisafe_jax.io import read_json

        d = Path(directory)
        info = read_json(d / "task_policy.json")
        cfg = config_from_dict(sac.SACConfig, info["config"], source=d / "task_policy.json")
        return cls(solver_config=cfg, params=serialization.msgpack_restore((d / "params.msgpack").read_bytes()),
                   action_dim=int(info["action_dim"]), penalty=float(info["penalty"]),
                   metrics=dict(info.get("metrics", {})))


def imagined_returns(env: ImaginationEnv, act_fn, act_params, key, batch: int = 512) -> dict:
    """Mean per-step reward, penalty and penalised reward of ``horizon``-step imagined rollouts under
    ``act_fn(act_params, key, obs (B, F)) -> (B, A)`` from ``batch`` starts (host floats). The env and
    ``act_params`` are arguments of the jitted rollout (not constants folded into it)."""
    def rollout(env, act_params, key):
        k0, key = jax.random.split(key)
        inner = env.reset_fn(env.params, k0, batch)

        def body(inner, k):
            k_a, k_s = jax.random.split(k)
            a = act_fn(act_params, k_a, env.obs_fn(env.params, inner))
            inner, r_pen, _, info = env.step_fn(env.params, inner, a, k_s)
            return inner, (info["reward"], info["penalty"], r_pen)

        _, out = jax.lax.scan(body, inner, jax.random.split(key, env.horizon))
        return jax.tree_util.tree_map(jnp.mean, out)

    r, pen, rp = jax.jit(rollout)(env, act_params, key)
    return {"reward": float(r), "penalty": float(pen), "penalized_reward": float(rp)}


def fit(config: LompoConfig, key, world_model, uncertainty, reward: RewardModel, starts: StartPool, *,
        workdir=None, progress: bool = False) -> TaskPolicy:
    """Train the task policy (module docstring) -> :class:`TaskPolicy`; resumable in ``workdir``.
    ``metrics`` also compares the learnt policy's imagined per-step reward and penalty with those
    of uniformly random actions from the same starts."""
    sc = sac_config(config)
    env = penalized_env(world_model, uncertainty, reward, starts, config.penalty, config.horizon)
    k_train, k_eval = jax.random.split(key)
    state, hist, seconds = sac.sac_train(sc, env, k_train, workdir=workdir, progress=progress)
    policy = TaskPolicy(solver_config=sc, params={"actor": jax.device_get(state.actor_params),
                                                  "critic": jax.device_get(state.critic_params)},
                        action_dim=int(world_model.config.action_dim), penalty=float(config.penalty))
    actor = policy.actor_fn()
    learnt = imagined_returns(env, lambda p, k, obs: actor(p, obs), state.actor_params, k_eval)
    a_dim = policy.action_dim
    rand = imagined_returns(env, lambda p, k, obs: jax.random.uniform(k, (obs.shape[0], a_dim), minval=-1.0,
                                                                       maxval=1.0), None, k_eval)
    last = hist[-1] if hist else {}
    metrics = {"updates": int(sc.num_updates), "seconds": float(seconds),
               "final": {k: float(v) for k, v in last.items() if isinstance(v, (int, float))},
               "imagined_policy": learnt, "imagined_random_actions": rand}
    return dataclasses.replace(policy, metrics=metrics)


__all__ = ["LompoConfig", "sac_config", "PenalizedEnvParams", "penalized_env", "TaskPolicy", "imagined_returns",
           "fit"]
