"""A reward head on frozen world-model latents: ``r_hat(z_t, a_t) ~ r_t``, the task reward received after ``a_t``.

The paper's offline model-based task policy (appendix "Offline MBRL", LOMPO) learns a dense task
reward ``r_theta(z, a)`` on the world model's latents; the safety pipeline itself has no reward.
Here an MLP on ``[feat, action]`` is fit by mean squared error to the *standardised* dataset rewards
(``(r - mean) / std``; the prediction is mapped back to reward units), with the world model frozen:
its posterior means are encoded once (:func:`reward_dataset`) and the head trains on those rows.
Whole trajectories (``group``) are held out for the fit's R² (``metrics["heldout_r2"]``: 1 - MSE /
variance of the held-out rewards; 0 is the constant predictor).

    data = reward_dataset(world_model, trajectories)        # feat (M, F), action (M, A), reward (M,), group (M,)
    head = fit_reward(RewardConfig(), key, **data)          # RewardModel
    r = head(feat (B, F), action (B, A))                    # (B,) reward units
"""

from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from unisafe_jax.metrics import r_squared


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """The head's MLP widths, AdamW settings, training steps (in jitted chunks) and the share of
    trajectories held out for the R²."""
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    weight_decay: float = 1e-4
    steps: int = 3000
    batch_size: int = 512
    chunk_steps: int = 500
    holdout_fraction: float = 0.1    # share of trajectories held out for the R² (0: none)

    def __post_init__(self):
        if min(self.steps, self.batch_size, self.chunk_steps) < 1 or not self.hidden:
            raise ValueError("RewardConfig: steps, batch_size, chunk_steps must be >= 1 and hidden non-empty")
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ValueError(f"RewardConfig.holdout_fraction must be in [0, 1), got {self.holdout_fraction}")
        if not self.lr > 0:
            raise ValueError(f"RewardConfig.lr must be > 0, got {self.lr}")


PRESETS = {
    "smoke": RewardConfig(hidden=(64, 64), steps=100, batch_size=128, chunk_steps=50),
    "quick": RewardConfig(steps=2000),
    "paper": RewardConfig(hidden=(512, 512, 512), steps=20_000, lr=3e-4),
}


class RewardMLP(nn.Module):
    """``[feat, action] -> (B,)`` standardised reward: Dense-LayerNorm-SiLU layers, a linear output."""
    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, feat, action):
        x = jnp.concatenate([feat, action], -1)
        for h in self.hidden:
            x = nn.silu(nn.LayerNorm()(nn.Dense(h)(x)))
        return nn.Dense(1)(x)[..., 0]


def reward_apply(params, config: RewardConfig, mean, std, feat, action) -> jax.Array:
    """Pure ``r_hat`` in reward units: (B, F), (B, A) -> (B,)."""
    return RewardMLP(tuple(config.hidden)).apply({"params": params}, feat, action) * std + mean


@dataclasses.dataclass(frozen=True)
class RewardModel:
    """A fitted reward head: ``head(feat (B, F), action (B, A)) -> (B,)`` in reward units."""
    config: RewardConfig
    params: Any
    mean: float
    std: float
    metrics: dict = dataclasses.field(default_factory=dict)

    def __call__(self, feat, action):
        return reward_apply(self.params, self.config, self.mean, self.std, feat, action)

    def save(self, directory) -> Path:
        """Write ``params.msgpack`` and ``reward.json`` (config, standardisation, metrics) -> the directory."""
        from flax import serialization

        from unisafe_jax.config_io import config_to_dict
        from unisafe_jax.io import atomic_write_bytes, write_json

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(d / "params.msgpack", serialization.to_bytes(jax.device_get(self.params)))
        write_json(d / "reward.json", {"config": config_to_dict(self.config), "mean": self.mean,
                                       "std": self.std, "metrics": self.metrics})
        return d

    @classmethod
    def load(cls, directory) -> "RewardModel":
        """Rebuild a head written by :meth:`save`."""
        from flax import serialization

        from unisafe_jax.config_io import config_from_dict
        from unisafe_jax.io import read_json

        d = Path(directory)
        info = read_json(d / "reward.json")
        cfg = config_from_dict(RewardConfig, info["config"], source=d / "reward.json")
        params = serialization.msgpack_restore((d / "params.msgpack").read_bytes())
        return cls(config=cfg, params=params, mean=float(info["mean"]), std=float(info["std"]),
                   metrics=dict(info.get("metrics", {})))


def reward_dataset(world_model, traj, key=None) -> dict:
    """Rows of every transition ``t < length - 1`` of ``traj``: ``feat`` (M, F) posterior means,
    ``action`` (M, A), ``reward`` (M,) received after the action, ``group`` (M,) trajectory index.
    The last valid step is left out: in an episode that ended, its action was taken from the
    terminal state, after the episode was over (the rollout keeps stepping). Needs ``traj.reward``
    (datasets collected by ``experiments.blocks_dataset`` keep it)."""
    if traj.reward is None:
        raise ValueError("these trajectories carry no reward (collected before rewards were kept?): "
                         "re-collect the dataset, e.g. into a fresh --out directory")
    enc = world_model.encode(traj, key)
    m = np.arange(traj.max_len)[None, :] < (np.asarray(traj.length)[:, None] - 1)
    if not m.any():
        raise ValueError("reward_dataset: no transitions (every trajectory has a single step)")
    group = np.broadcast_to(np.arange(traj.num)[:, None], m.shape)[m]
    return {"feat": np.asarray(enc["feat"])[m].astype(np.float32),
            "action": np.asarray(traj.action)[m].astype(np.float32),
            "reward": np.asarray(traj.reward)[m].astype(np.float32), "group": group.astype(np.int32)}


@struct.dataclass
class _State:
    params: Any
    opt_state: Any
    key: jax.Array
    step: jax.Array


def fit_reward(config: RewardConfig, key, feat, action, reward, group=None, *, workdir=None,
               progress: bool = False) -> RewardModel:
    """Fit the head on rows ``feat`` (M, F), ``action`` (M, A), ``reward`` (M,) (see the module
    docstring); ``group`` (M,) trajectory ids for the held-out split (None: rows are held out).
    Resumes from ``workdir``'s checkpoints (:func:`unisafe_jax.training.run_loop`)."""
    from unisafe_jax.training import run_loop

    feat, action, reward = (np.asarray(x, np.float32) for x in (feat, action, reward))
    if feat.ndim != 2 or action.ndim != 2 or reward.ndim != 1 or not (len(feat) == len(action) == len(reward)):
        raise ValueError(f"fit_reward: need feat (M, F), action (M, A), reward (M,), got {feat.shape}, "
                         f"{action.shape}, {reward.shape}")
    if len(reward) < 2:
        raise ValueError(f"fit_reward: {len(reward)} rows; need >= 2")
    for name, x in (("feat", feat), ("action", action), ("reward", reward)):
        if not np.isfinite(x).all():
            raise ValueError(f"fit_reward: {name} contains NaN or inf")
    group = np.arange(len(reward)) if group is None else np.asarray(group)
    k_split, k_init, k_train = jax.random.split(key, 3)
    ids = np.unique(group)
    n_held = min(int(round(config.holdout_fraction * len(ids))), len(ids) - 1)   # keep >= 1 group to train on
    held_ids = np.asarray(jax.random.permutation(k_split, ids))[:n_held] if len(ids) > 1 else ids[:0]
    held = np.isin(group, held_ids)
    tr = ~held
    mean, std = float(reward[tr].mean()), float(reward[tr].std())
    std = std if std > 1e-6 else 1.0
    x_f, x_a = jnp.asarray(feat[tr]), jnp.asarray(action[tr])
    y = jnp.asarray((reward[tr] - mean) / std)
    model = RewardMLP(tuple(config.hidden))
    params = model.init(k_init, x_f[:1], x_a[:1])["params"]
    tx = optax.adamw(config.lr, weight_decay=config.weight_decay)
    n = int(y.shape[0])

    def loss_fn(p, data, i):
        f, a, t = data
        return jnp.mean((model.apply({"params": p}, f[i], a[i]) - t[i]) ** 2)

    @partial(jax.jit, static_argnums=2)
    def chunk_jit(state, data, length):     # the rows are an argument, not constants in the program
        def step(s, _):
            k, k_b = jax.random.split(s.key)
            i = jax.random.randint(k_b, (config.batch_size,), 0, n)
            loss, g = jax.value_and_grad(loss_fn)(s.params, data, i)
            upd, opt = tx.update(g, s.opt_state, s.params)
            return _State(optax.apply_updates(s.params, upd), opt, k, s.step + 1), loss
        state, losses = jax.lax.scan(step, state, None, length=length)
        return state, {"loss": jnp.mean(losses)}

    chunk = lambda state, length: chunk_jit(state, (x_f, x_a, y), length)

    state = _State(params, tx.init(params), k_train, jnp.zeros((), jnp.int32))
    state, loop = run_loop(state, chunk, config.steps, config.chunk_steps, workdir=workdir, progress=progress,
                           desc="reward head")
    head = RewardModel(config=config, params=jax.device_get(state.params), mean=mean, std=std)
    predict = jax.jit(lambda p, f, a: reward_apply(p, config, mean, std, f, a))
    pred_tr = np.asarray(predict(head.params, x_f, x_a))
    metrics = {"rows": int(n), "heldout_rows": int(held.sum()), "heldout_trajectories": int(n_held),
               "reward_mean": mean, "reward_std": std, "train_r2": r_squared(pred_tr, reward[tr]),
               "train_mse": float(np.mean((pred_tr - reward[tr]) ** 2)), "steps": loop.steps,
               "seconds": loop.seconds, "final_loss": loop.history[-1]["loss"] if loop.history else None}
    if held.any():
        pred_h = np.asarray(predict(head.params, jnp.asarray(feat[held]), jnp.asarray(action[held])))
        metrics.update(heldout_r2=r_squared(pred_h, reward[held]), heldout_mse=float(np.mean((pred_h - reward[held]) ** 2)))
    return dataclasses.replace(head, metrics=metrics)


__all__ = ["RewardConfig", "PRESETS", "RewardMLP", "RewardModel", "reward_apply", "reward_dataset", "fit_reward"]
