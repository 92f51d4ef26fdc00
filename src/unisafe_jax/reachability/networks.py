"""Value and policy networks for the reachability solvers (Flax Linen, applied functionally).

* :class:`QNetwork`   discrete actions:  (B, F) -> Q (B, nA)      (DDQN, CQL, COMBO)
* :class:`Critic`     continuous actions: (B, F), (B, A) -> Q (B,)  (SAC; twin critics are two
  separate parameter sets of this module, vmapped -- never a shared trunk)
* :class:`Actor`      (B, F) -> mean (B, A), log_std (B, A) of a tanh-squashed Gaussian
"""

from __future__ import annotations

from typing import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.Dense(h)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return nn.Dense(self.out)(x)


class QNetwork(nn.Module):
    """Q(z, .) for ``num_actions`` discrete actions."""
    hidden: Sequence[int] = (100, 100)
    num_actions: int = 3
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, self.num_actions, self.layer_norm)(obs)


class Critic(nn.Module):
    """Q(z, a) for a continuous action."""
    hidden: Sequence[int] = (512, 512, 512, 512)
    layer_norm: bool = True

    @nn.compact
    def __call__(self, obs, action):
        return MLP(self.hidden, 1, self.layer_norm)(jnp.concatenate([obs, action], -1))[..., 0]


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy; actions in [-1, 1]^A."""
    hidden: Sequence[int] = (512, 512, 512, 512)
    action_dim: int = 1
    layer_norm: bool = True

    @nn.compact
    def __call__(self, obs):
        out = MLP(self.hidden, 2 * self.action_dim, self.layer_norm)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1.0)
        return mean, log_std


def tanh_gaussian(mean, log_std) -> distrax.Distribution:
    """The squashed policy distribution (distrax handles the tanh log-det stably)."""
    base = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))
    return distrax.Transformed(base, distrax.Block(distrax.Tanh(), ndims=1))


def sample_action(mean, log_std, key) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample a (B, A) in (-1, 1) and its log-probability (B,)."""
    return tanh_gaussian(mean, log_std).sample_and_log_prob(seed=key)


__all__ = ["MLP", "QNetwork", "Critic", "Actor", "tanh_gaussian", "sample_action"]
