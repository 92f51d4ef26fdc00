"""Flax Linen building blocks of the world model (applied functionally by ``model.py``).

All modules take batch-first inputs with arbitrary leading dims ``(..., features)``; image
modules take ``(..., H, W, C)``. Norm: LayerNorm (computed in float32); activation: SiLU.
``dtype`` is the compute dtype of convs / dense layers (params stay float32).
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def symlog(x):
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x):
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


class DenseNormAct(nn.Module):
    """Dense -> LayerNorm -> SiLU."""

    units: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = nn.Dense(self.units, use_bias=False, dtype=self.dtype)(x)
        x = nn.LayerNorm(epsilon=1e-3, dtype=jnp.float32)(x)
        return nn.silu(x)


class MLP(nn.Module):
    """``layers`` x DenseNormAct, then an optional linear output of size ``out``."""

    layers: int
    units: int
    out: int | None = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        for _ in range(self.layers):
            x = DenseNormAct(self.units, self.dtype)(x)
        if self.out is not None:
            x = nn.Dense(self.out, dtype=jnp.float32)(x)
        return x


def _flatten_leading(x, trailing: int):
    lead = x.shape[: x.ndim - trailing]
    return x.reshape((-1,) + x.shape[x.ndim - trailing:]), lead


class ConvEncoder(nn.Module):
    """(..., H, W, C) in [-0.5, 0.5] -> (..., E): stride-2 4x4 convs down to ``min_res``."""

    depth: int
    kernel: int = 4
    min_res: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x, lead = _flatten_leading(x, 3)
        ch = self.depth
        while x.shape[-2] > self.min_res:
            x = nn.Conv(ch, (self.kernel, self.kernel), strides=(2, 2), padding="SAME",
                        use_bias=False, dtype=self.dtype)(x)
            x = nn.LayerNorm(epsilon=1e-3, dtype=jnp.float32)(x)
            x = nn.silu(x)
            ch *= 2
        return x.reshape(lead + (-1,))


class ConvDecoder(nn.Module):
    """(..., F) -> (..., size, size, channels) mean image in [-0.5, 0.5] space (mirror of encoder)."""

    depth: int
    size: int
    channels: int
    kernel: int = 4
    min_res: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, feat):
        feat, lead = _flatten_leading(feat, 1)
        layers, res = 0, self.size
        while res > self.min_res:
            res //= 2
            layers += 1
        ch = self.depth * 2 ** (layers - 1)
        x = nn.Dense(self.min_res * self.min_res * ch, dtype=self.dtype)(feat)
        x = x.reshape((-1, self.min_res, self.min_res, ch))
        for i in range(layers):
            last = i == layers - 1
            ch //= 2
            out = self.channels if last else ch
            # the output layer stays float32: its bias / kernel gradients sum over every pixel
            x = nn.ConvTranspose(out, (self.kernel, self.kernel), strides=(2, 2), padding="SAME",
                                 use_bias=last, dtype=jnp.float32 if last else self.dtype)(x)
            if not last:
                x = nn.LayerNorm(epsilon=1e-3, dtype=jnp.float32)(x)
                x = nn.silu(x)
        x = x.astype(jnp.float32)
        return x.reshape(lead + x.shape[1:])


class NormGRU(nn.Module):
    """DreamerV3 GRU: one Dense over [x, h] -> LayerNorm -> reset / candidate / update gates.

    ``h' = u * tanh(r * c) + (1 - u) * h`` with ``u = sigmoid(z_u - 1)`` (biased to keep h).
    """

    size: int

    @nn.compact
    def __call__(self, x, h):
        parts = nn.Dense(3 * self.size, use_bias=False)(jnp.concatenate([x, h], -1))
        parts = nn.LayerNorm(epsilon=1e-3)(parts)
        reset, cand, update = jnp.split(parts, 3, -1)
        reset = nn.sigmoid(reset)
        cand = jnp.tanh(reset * cand)
        update = nn.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h


class StatsHead(nn.Module):
    """DenseNormAct -> linear to the stochastic distribution's raw statistics (2S or S*C)."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.out)(DenseNormAct(self.hidden)(x))


class MultiEncoder(nn.Module):
    """Observation dict -> embedding: CNN over all images (stacked on channels) ++ MLP over vectors."""

    image_keys: Sequence[str]
    vector_keys: Sequence[str]
    depth: int
    kernel: int
    min_res: int
    mlp_layers: int
    mlp_units: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs):
        outs = []
        if self.image_keys:
            img = jnp.concatenate([obs[k].astype(jnp.float32) / 255.0 - 0.5 for k in self.image_keys], -1)
            outs.append(ConvEncoder(self.depth, self.kernel, self.min_res, self.dtype)(img.astype(self.dtype)))
        if self.vector_keys:
            vec = jnp.concatenate([symlog(obs[k].astype(jnp.float32)) for k in self.vector_keys], -1)
            outs.append(MLP(self.mlp_layers, self.mlp_units, dtype=self.dtype)(vec))
        return jnp.concatenate([o.astype(jnp.float32) for o in outs], -1)


class MultiDecoder(nn.Module):
    """feat -> dict: images as float means in [0, 1], vectors in the original (symexp) space."""

    image_keys: Sequence[str]
    vector_keys: Sequence[str]
    vector_dims: Sequence[int]
    size: int
    depth: int
    kernel: int
    min_res: int
    mlp_layers: int
    mlp_units: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, feat):
        out = {}
        if self.image_keys:
            img = ConvDecoder(self.depth, self.size, 3 * len(self.image_keys), self.kernel,
                              self.min_res, self.dtype)(feat.astype(self.dtype))
            for i, k in enumerate(self.image_keys):
                out[k] = img[..., 3 * i: 3 * i + 3] + 0.5
        if self.vector_keys:
            vec = MLP(self.mlp_layers, self.mlp_units, out=sum(self.vector_dims), dtype=self.dtype)(feat)
            start = 0
            for k, d in zip(self.vector_keys, self.vector_dims):
                out[k] = symexp(vec[..., start:start + d])  # trained in symlog space
                start += d
        return out
