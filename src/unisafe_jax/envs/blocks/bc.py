"""Behaviour cloning of the block-plucking task from safe (successful) demonstrations.

Input features per step: proprio (8) ‖ privileged block poses (21) ‖ phase t / 100 (1) = 30;
target: the demonstrated action (7,). A Flax MLP trained by mean squared error with Adam
(``lax.scan`` over minibatch steps inside one jit). The paper's second task policy is a
Diffusion Policy on images; this is a deliberately simple state-based stand-in that imitates the
successful scripted demonstrations (its own errors then produce new failures).

``train_bc(traj, BCConfig(), key) -> (params, losses)``; ``save`` / ``load_policy`` for
``experiments.blocks_dataset --policy bc --policy-checkpoint DIR``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.io import atomic_write_bytes, write_json

FEATURES = 30


@dataclasses.dataclass(frozen=True)
class BCConfig:
    hidden: tuple = (256, 256)
    learning_rate: float = 1e-3
    batch_size: int = 256
    num_steps: int = 5000
    successes_only: bool = True


class MLP(nn.Module):
    hidden: tuple

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return jnp.tanh(nn.Dense(7)(x))


def features(proprio, privileged, t):
    """(…, 30) BC input from proprio (…, 8), privileged (…, 21), step index t (…)."""
    return jnp.concatenate([proprio, privileged, (jnp.asarray(t, jnp.float32) / 100.0)[..., None]], -1)


def dataset_arrays(traj: Trajectories, successes_only: bool = True):
    """Flatten valid (feature, action) pairs; drop failed trajectories if asked."""
    if "proprio" not in traj.obs:
        raise ValueError("BC needs obs['proprio'] in the trajectories")
    keep = np.ones(traj.num, bool)
    if successes_only:
        keep = ~(np.asarray(traj.label) == -1).any(axis=1)
    if not keep.any():
        raise ValueError("no safe trajectories to clone")
    valid = traj.valid_mask() & keep[:, None]
    t = np.broadcast_to(np.arange(traj.max_len)[None], valid.shape)
    x = np.asarray(features(jnp.asarray(np.asarray(traj.obs["proprio"])[valid]),
                            jnp.asarray(np.asarray(traj.state)[valid]), jnp.asarray(t[valid])))
    return x, np.asarray(traj.action)[valid]


def train_bc(traj: Trajectories, cfg: BCConfig = BCConfig(), key=None):
    key = jax.random.PRNGKey(0) if key is None else key
    x, y = dataset_arrays(traj, cfg.successes_only)
    x, y = jnp.asarray(x), jnp.asarray(y)
    model = MLP(cfg.hidden)
    k_init, k_train = jax.random.split(key)
    params = model.init(k_init, x[:1])
    opt = optax.adam(cfg.learning_rate)

    def loss_fn(p, xb, yb):
        return jnp.mean((model.apply(p, xb) - yb) ** 2)

    @jax.jit
    def run(params, key):
        def step(c, k):
            p, s = c
            i = jax.random.randint(k, (cfg.batch_size,), 0, x.shape[0])
            loss, g = jax.value_and_grad(loss_fn)(p, x[i], y[i])
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), loss
        (p, _), losses = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, cfg.num_steps))
        return p, losses

    params, losses = run(params, k_train)
    return params, np.asarray(losses)


def save(path: Path, cfg: BCConfig, params) -> None:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path / "params.msgpack", serialization.to_bytes(params))
    write_json(path / "config.json", cfg)


@dataclasses.dataclass(frozen=True)
class BCPolicy:
    params: dict
    hidden: tuple

    def init(self, key, state):
        return {}

    def act(self, carry, state):
        x = features(state.obs["proprio"], state.obs["privileged"], state.info["t"])
        return carry, MLP(self.hidden).apply(self.params, x)


def load_policy(path: Path, env=None) -> BCPolicy:
    path = Path(path)
    raw = json.loads((path / "config.json").read_text())
    hidden = tuple(raw["hidden"])
    template = MLP(hidden).init(jax.random.PRNGKey(0), jnp.zeros((1, FEATURES)))
    params = serialization.from_bytes(template, (path / "params.msgpack").read_bytes())
    return BCPolicy(params=params, hidden=hidden)
