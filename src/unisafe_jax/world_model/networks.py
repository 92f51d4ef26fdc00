"""Flax Linen building blocks of the world model (applied functionally by ``model.py``).

All modules take batch-first inputs with arbitrary leading dims ``(..., features)``; image
modules take ``(..., H, W, C)``. Norm: LayerNorm (computed in float32); activation: SiLU.
``dtype`` is the compute dtype of convs / dense layers (params stay float32).

``conv_impl`` of the image modules picks how the 4x4 stride-2 convolutions (and the decoder's
sub-pixel transposed ones) are computed: ``"xla"`` -- ``lax.conv_general_dilated`` (cuDNN on a GPU);
``"patches"`` -- the input's k x k windows gathered by strided slices (im2col) and one matmul per
layer (:func:`conv_patches`). Same parameters, same numbers up to float reassociation. Under ``vmap``
over seeds (each seed its own kernel) XLA turns a convolution into a grouped convolution, which cuDNN
runs slowly; the patches path becomes one batched matmul (a ``dot_general`` with the seed axis as a
batch dimension) instead. Kernel-2 layers are matmuls either way (:class:`PatchConv`).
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


CONV_IMPLS = ("xla", "patches")


def _check_impl(impl: str) -> None:
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv_impl must be one of {CONV_IMPLS}, got {impl!r}")


def _windows(xp, k: int, stride: int, out_h: int, out_w: int):
    """(N, Ho, Wo, k*k*C) windows of an already padded xp (N, Hp, Wp, C): entry (i, j, c) of output
    pixel (m, n) is xp[:, stride*m + i, stride*n + j, c] -- the HWIO order of a conv kernel."""
    n, _, _, c = xp.shape
    cols = [jax.lax.slice(xp, (0, i, j, 0), (n, i + stride * (out_h - 1) + 1, j + stride * (out_w - 1) + 1, c),
                          (1, stride, stride, 1)) for i in range(k) for j in range(k)]
    return jnp.stack(cols, axis=3).reshape(n, out_h, out_w, k * k * c)


def conv_patches(x, kernel, stride: int = 2):
    """``nn.Conv(..., strides=stride, padding="SAME")`` of x (N, H, W, Cin) with kernel (k, k, Cin, Cout),
    computed as im2col (strided slices of the padded input) and one matmul (N Ho Wo, k k Cin) x
    (k k Cin, Cout). SAME padding as XLA's: total ``max((out - 1) stride + k - H, 0)``, the smaller half
    before."""
    n, h, w, c = x.shape
    k = kernel.shape[0]
    pads = []
    for size in (h, w):
        out = -(-size // stride)
        total = max((out - 1) * stride + k - size, 0)
        pads.append((total // 2, total - total // 2, out))
    xp = jnp.pad(x, ((0, 0), pads[0][:2], pads[1][:2], (0, 0)))
    cols = _windows(xp, k, stride, pads[0][2], pads[1][2])
    return cols @ kernel.reshape(k * k * c, kernel.shape[-1])


class StridedConv(nn.Module):
    """Drop-in for ``nn.Conv(features, (kernel, kernel), strides=(2, 2), padding="SAME", use_bias=False)``
    (same parameter ``kernel`` (k, k, Cin, Cout), same initialisation and outputs) computed by
    ``impl``: ``"xla"`` (``lax.conv_general_dilated``) or ``"patches"`` (:func:`conv_patches`)."""

    features: int
    kernel: int = 4
    impl: str = "xla"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        _check_impl(self.impl)
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (self.kernel, self.kernel, x.shape[-1], self.features))
        x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        if self.impl == "patches":
            return conv_patches(x, kernel, 2)
        return jax.lax.conv_general_dilated(x, kernel, (2, 2), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _flatten_leading(x, trailing: int):
    lead = x.shape[: x.ndim - trailing]
    return x.reshape((-1,) + x.shape[x.ndim - trailing:]), lead


class PatchConv(nn.Module):
    """``nn.Conv(features, (2, 2), strides=(2, 2))`` as a space-to-depth reshape and one matmul
    (same parameter, same outputs: 2x2 stride-2 windows do not overlap). Convolutions with few
    channels run at a few GFLOP/s on XLA:CPU; a matmul does not."""

    features: int
    use_bias: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        n, h, w, c = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (2, 2, c, self.features))
        patches = x.reshape(n, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, h // 2, w // 2, 4 * c)
        y = patches.astype(self.dtype) @ kernel.reshape(4 * c, self.features).astype(self.dtype)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,)).astype(self.dtype)
        return y


class PatchConvTranspose(nn.Module):
    """``nn.ConvTranspose(features, (2, 2), strides=(2, 2), padding="SAME")`` as one matmul and a
    depth-to-space reshape (same parameter, same outputs; Flax applies the kernel flipped)."""

    features: int
    use_bias: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        n, h, w, c = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (2, 2, c, self.features))
        k = kernel[::-1, ::-1].transpose(2, 0, 1, 3).reshape(c, 4 * self.features)
        y = (x.astype(self.dtype) @ k.astype(self.dtype)).reshape(n, h, w, 2, 2, self.features)
        y = y.transpose(0, 1, 3, 2, 4, 5).reshape(n, 2 * h, 2 * w, self.features)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,)).astype(self.dtype)
        return y


class ConvEncoder(nn.Module):
    """(..., H, W, C) in [-0.5, 0.5] -> (..., E): stride-2 convs (``kernel`` 4 as Dreamer; 2:
    non-overlapping patches, computed as matmuls) down to ``min_res``."""

    depth: int
    kernel: int = 4
    min_res: int = 4
    dtype: Any = jnp.float32
    conv_impl: str = "xla"            # kernel 4: "xla" | "patches" (see the module docstring)

    @nn.compact
    def __call__(self, x):
        x, lead = _flatten_leading(x, 3)
        ch = self.depth
        i = 0
        while x.shape[-2] > self.min_res:
            if self.kernel == 2:
                x = PatchConv(ch, dtype=self.dtype, name=f"Conv_{i}")(x)
            else:
                x = StridedConv(ch, self.kernel, self.conv_impl, dtype=self.dtype, name=f"Conv_{i}")(x)
            i += 1
            x = nn.LayerNorm(epsilon=1e-3, dtype=jnp.float32, name=f"LayerNorm_{i - 1}")(x)
            x = nn.silu(x)
            ch *= 2
        return x.reshape(lead + (-1,))


def conv_transpose_2x(x, kernel, impl: str = "xla"):
    """``nn.ConvTranspose(k=4, stride 2, padding "SAME")`` of x (N, H, W, Cin) with kernel
    (4, 4, Cin, Cout), computed as one stride-1 2x2 convolution with 4 x Cout outputs followed by
    a pixel shuffle (the sub-pixel identity). Output pixel (2m + a, 2n + b) sees inputs rows
    {m - 1 + a, m + a} with taps kernel[a::2] (same for columns), so phase (a, b) is the 2x2 conv
    with kernel[a::2, b::2] read at offset (a, b). Same numbers as the transposed conv; on an H100
    XLA's lhs-dilated transposed-conv path made the paper decoder's fwd+bwd 10x slower than the
    encoder's (64 vs 6.4 ms). ``impl="patches"``: the 2x2 conv as im2col + one matmul."""
    _check_impl(impl)
    n, h, w, cin = x.shape
    cout = kernel.shape[-1]
    phases = jnp.stack([kernel[a::2, b::2] for a in range(2) for b in range(2)], axis=-2)  # (2,2,Cin,4,Cout)
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    if impl == "patches":
        y = _windows(xp, 2, 1, h + 1, w + 1) @ phases.reshape(4 * cin, 4 * cout)
    else:
        y = jax.lax.conv_general_dilated(xp, phases.reshape(2, 2, cin, 4 * cout), (1, 1), "VALID",
                                         dimension_numbers=("NHWC", "HWIO", "NHWC"))
    y = y.reshape(n, h + 1, w + 1, 2, 2, cout)
    rows = [jnp.stack([y[:, a:a + h, b:b + w, a, b] for b in range(2)], axis=3) for a in range(2)]
    out = jnp.stack(rows, axis=2)                                   # (N, H, 2, W, 2, Cout)
    return out.reshape(n, 2 * h, 2 * w, cout)


class ConvTranspose2x(nn.Module):
    """Drop-in for ``nn.ConvTranspose(features, (4, 4), strides=(2, 2), padding="SAME")``: same
    parameters (``kernel`` (4, 4, Cin, Cout), ``bias``), same outputs, computed by
    :func:`conv_transpose_2x`."""

    features: int
    use_bias: bool = True
    dtype: Any = jnp.float32
    impl: str = "xla"                 # "xla" | "patches" (:func:`conv_transpose_2x`)

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (4, 4, x.shape[-1], self.features))
        y = conv_transpose_2x(x.astype(self.dtype), kernel.astype(self.dtype), self.impl)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,)).astype(self.dtype)
        return y


class ConvDecoder(nn.Module):
    """(..., F) -> (..., size, size, channels) mean image in [-0.5, 0.5] space (mirror of encoder)."""

    depth: int
    size: int
    channels: int
    kernel: int = 4
    min_res: int = 4
    dtype: Any = jnp.float32
    subpixel: bool = True             # kernel 4: ConvTranspose2x (same function, faster on GPUs)
    conv_impl: str = "xla"            # of ConvTranspose2x: "xla" | "patches"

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
            dt = jnp.float32 if last else self.dtype
            if self.kernel == 4 and self.subpixel:   # same parameters and outputs, faster on GPUs
                x = ConvTranspose2x(out, use_bias=last, dtype=dt, impl=self.conv_impl, name=f"ConvTranspose_{i}")(x)
            elif self.kernel == 2:                   # non-overlapping: a matmul + depth-to-space
                x = PatchConvTranspose(out, use_bias=last, dtype=dt, name=f"ConvTranspose_{i}")(x)
            else:
                x = nn.ConvTranspose(out, (self.kernel, self.kernel), strides=(2, 2), padding="SAME",
                                     use_bias=last, dtype=dt, name=f"ConvTranspose_{i}")(x)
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
    dtype: Any = jnp.float32          # of the Dense; the LayerNorm, gates and state stay float32

    @nn.compact
    def __call__(self, x, h):
        parts = nn.Dense(3 * self.size, use_bias=False, dtype=self.dtype)(jnp.concatenate([x, h], -1))
        parts = nn.LayerNorm(epsilon=1e-3, dtype=jnp.float32)(parts.astype(jnp.float32))
        reset, cand, update = jnp.split(parts, 3, -1)
        reset = nn.sigmoid(reset)
        cand = jnp.tanh(reset * cand)
        update = nn.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h


class StatsHead(nn.Module):
    """DenseNormAct -> linear to the stochastic distribution's raw statistics (2S or S*C)."""

    hidden: int
    out: int
    dtype: Any = jnp.float32          # of the hidden layer; the statistics come out of a float32 Dense

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.out)(DenseNormAct(self.hidden, self.dtype)(x))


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
    conv_impl: str = "xla"

    @nn.compact
    def __call__(self, obs):
        outs = []
        if self.image_keys:
            img = jnp.concatenate([obs[k].astype(jnp.float32) / 255.0 - 0.5 for k in self.image_keys], -1)
            outs.append(ConvEncoder(self.depth, self.kernel, self.min_res, self.dtype,
                                    self.conv_impl)(img.astype(self.dtype)))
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
    conv_impl: str = "xla"

    @nn.compact
    def __call__(self, feat):
        out = {}
        if self.image_keys:
            img = ConvDecoder(self.depth, self.size, 3 * len(self.image_keys), self.kernel,
                              self.min_res, self.dtype, conv_impl=self.conv_impl)(feat.astype(self.dtype))
            for i, k in enumerate(self.image_keys):
                out[k] = img[..., 3 * i: 3 * i + 3] + 0.5
        if self.vector_keys:
            vec = MLP(self.mlp_layers, self.mlp_units, out=sum(self.vector_dims), dtype=self.dtype)(feat)
            start = 0
            for k, d in zip(self.vector_keys, self.vector_dims):
                out[k] = symexp(vec[..., start:start + d])  # trained in symlog space
                start += d
        return out
