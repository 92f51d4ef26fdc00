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
import functools
import json
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from unisafe_jax.config_io import config_from_dict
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
    chunk_steps: int = 500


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


@flax.struct.dataclass
class BCState:
    params: dict
    opt_state: Any
    key: jax.Array
    step: jax.Array      # () int32


def train_bc(traj: Trajectories, cfg: BCConfig = BCConfig(), key=None, workdir=None, progress: bool = False):
    """Fit the BC policy by MSE on (feature, action) pairs -> (params, per-step losses). Runs on the
    shared host loop (:func:`unisafe_jax.training.run_loop`): ``workdir`` makes it resumable."""
    from unisafe_jax.training import run_loop

    key = jax.random.PRNGKey(0) if key is None else key
    x, y = dataset_arrays(traj, cfg.successes_only)
    x, y = jnp.asarray(x), jnp.asarray(y)
    model = MLP(cfg.hidden)
    k_init, k_train = jax.random.split(key)
    params = model.init(k_init, x[:1])
    opt = optax.adam(cfg.learning_rate)

    def loss_fn(p, xb, yb):
        return jnp.mean((model.apply(p, xb) - yb) ** 2)

    @functools.partial(jax.jit, static_argnums=3)
    def chunk(state, x, y, n):
        def step(c, _):
            key, k = jax.random.split(c.key)
            i = jax.random.randint(k, (cfg.batch_size,), 0, x.shape[0])
            loss, g = jax.value_and_grad(loss_fn)(c.params, x[i], y[i])
            upd, opt_state = opt.update(g, c.opt_state, c.params)
            return BCState(optax.apply_updates(c.params, upd), opt_state, key, c.step + 1), loss
        return jax.lax.scan(step, state, None, length=n)

    losses = []

    def chunk_fn(state, n):
        state, l = chunk(state, x, y, n)
        losses.append(np.asarray(l))
        return state, {"loss": l}

    state = BCState(params, opt.init(params), k_train, jnp.zeros((), jnp.int32))
    state, _ = run_loop(state, chunk_fn, cfg.num_steps, cfg.chunk_steps, workdir=workdir, progress=progress,
                        desc="bc", checkpoint_every_s=60.0)
    return state.params, (np.concatenate(losses) if losses else np.zeros(0, np.float32))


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
    hidden = config_from_dict(BCConfig, raw, source=path / "config.json").hidden
    template = MLP(hidden).init(jax.random.PRNGKey(0), jnp.zeros((1, FEATURES)))
    params = serialization.from_bytes(template, (path / "params.msgpack").read_bytes())
    return BCPolicy(params=params, hidden=hidden)
