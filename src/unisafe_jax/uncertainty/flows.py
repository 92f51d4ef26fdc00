"""Neural spline flow density estimator (the paper's DensityEst baseline).

A stack of ``distrax.MaskedCoupling`` layers with ``distrax.RationalQuadraticSpline`` bijectors
(alternating parity masks; each conditioner an MLP whose last layer starts at zero, so the flow
starts as the identity) on standardised data, base ``N(0, I)``. Trained by maximum likelihood.
``flow_log_prob`` returns the log density in the data's own units (the standardisation
Jacobian included), so the density integrates to one; the OOD score is ``-log p``.

``train_noise`` adds Gaussian noise of that std (in standardised units) to every training batch:
a dequantisation that keeps degenerate dims (one-hot actions) from collapsing the density.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import distrax
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from unisafe_jax.sharding import constrain_batch, replicate
from unisafe_jax.uncertainty.training import run_chunks


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    dim: int
    num_layers: int = 4
    hidden: int = 256
    num_bins: int = 8
    spline_range: float = 6.0  # splines act on [-r, r] (standardised), identity outside
    lr: float = 3e-4
    batch_size: int = 256
    num_steps: int = 10_000
    chunk_steps: int = 500
    train_noise: float = 0.01

    def __post_init__(self):
        if self.dim < 2:
            raise ValueError(f"a coupling flow needs dim >= 2, got {self.dim}")
        if self.num_layers < 1 or self.hidden < 1 or self.num_bins < 2:
            raise ValueError(f"bad flow sizes: {self}")


class _Conditioner(nn.Module):
    dim: int
    hidden: int
    num_params: int

    @nn.compact
    def __call__(self, x):
        h = nn.relu(nn.Dense(self.hidden)(x))
        h = nn.relu(nn.Dense(self.hidden)(h))
        out = nn.Dense(self.dim * self.num_params, kernel_init=nn.initializers.zeros)(h)
        return out.reshape(x.shape[:-1] + (self.dim, self.num_params))


class SplineFlow(nn.Module):
    """x (B, dim) standardised -> log density (B,) under the flow."""

    config: FlowConfig

    @nn.compact
    def __call__(self, x):
        c = self.config
        mask = (jnp.arange(c.dim) % 2) == 0
        layers = []
        for _ in range(c.num_layers):
            layers.append(distrax.MaskedCoupling(
                mask=mask,
                conditioner=_Conditioner(c.dim, c.hidden, 3 * c.num_bins + 1),
                bijector=lambda p: distrax.RationalQuadraticSpline(
                    p, range_min=-c.spline_range, range_max=c.spline_range, boundary_slopes="identity")))
            mask = ~mask
        base = distrax.MultivariateNormalDiag(jnp.zeros(c.dim), jnp.ones(c.dim))
        flow = distrax.Transformed(base, distrax.Chain(layers))
        return flow.log_prob(x)


@flax.struct.dataclass
class FlowParams:
    net: Any
    mean: jax.Array
    std: jax.Array


def init_flow(config: FlowConfig, key, mean=None, std=None) -> FlowParams:
    net = jax.jit(SplineFlow(config).init)(key, jnp.zeros((1, config.dim)))["params"]
    mean = jnp.zeros(config.dim) if mean is None else jnp.asarray(mean)
    std = jnp.ones(config.dim) if std is None else jnp.asarray(std)
    return FlowParams(net=net, mean=mean, std=std)


def flow_log_prob(params: FlowParams, config: FlowConfig, x):
    """Log density of x (B, dim) in data units -> (B,)."""
    x = jnp.asarray(x)
    if x.ndim != 2 or x.shape[1] != config.dim:
        raise ValueError(f"x must have shape (B, {config.dim}), got {x.shape}")
    return _log_prob(params, config, x)


@functools.partial(jax.jit, static_argnums=1)
def _log_prob(params: FlowParams, config: FlowConfig, x):
    xs = (x - params.mean) / params.std
    return SplineFlow(config).apply({"params": params.net}, xs) - jnp.sum(jnp.log(params.std))


@flax.struct.dataclass
class FlowTrainState:
    step: jax.Array
    params: FlowParams
    opt_state: Any
    key: jax.Array


@functools.partial(jax.jit, static_argnums=(0, 4))
def _flow_chunk(config: FlowConfig, state: FlowTrainState, xs_all, m, n: int):
    """n Adam steps on standardised data xs_all (P, dim) in a ``lax.scan``, drawing from its first
    ``m`` (traced) rows."""
    opt = optax.adam(config.lr)
    module = SplineFlow(config)

    def step(state, _):
        key, k1, k2 = jax.random.split(state.key, 3)
        idx = jax.random.randint(k1, (config.batch_size,), 0, m)
        xb = xs_all[idx] + config.train_noise * jax.random.normal(k2, (config.batch_size, config.dim))
        xb = constrain_batch(xb)  # split over devices inside sharding.data_parallel
        loss, grads = jax.value_and_grad(lambda p: -jnp.mean(module.apply({"params": p}, xb)))(state.params.net)
        updates, opt_state = opt.update(grads, state.opt_state, state.params.net)
        net = optax.apply_updates(state.params.net, updates)
        return FlowTrainState(state.step + 1, state.params.replace(net=net), opt_state, key), loss

    return jax.lax.scan(step, state, None, length=n)


def train_flow(config: FlowConfig, key, data, mask=None, out_dir: str | Path | None = None,
               progress: bool = True):
    """Maximum-likelihood fit on data (M, dim) (rows with ``mask`` False dropped)."""
    data = np.asarray(data, np.float32)
    if data.ndim != 2 or data.shape[1] != config.dim:
        raise ValueError(f"data must have shape (M, dim={config.dim}), got {data.shape}")
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != (data.shape[0],):
            raise ValueError(f"mask must have shape ({data.shape[0]},), got {mask.shape}")
        data = data[mask]
    if data.shape[0] < 2:
        raise ValueError("need at least 2 training points")
    if not np.isfinite(data).all():
        raise ValueError("data contain NaN or inf")
    k_init, k_train = jax.random.split(key)
    params = init_flow(config, k_init, data.mean(0), np.maximum(data.std(0), 1e-3))
    opt = optax.adam(config.lr)
    state = FlowTrainState(step=jnp.asarray(0, jnp.int32), params=params,
                           opt_state=opt.init(params.net), key=k_train)
    from unisafe_jax.uncertainty.ensemble import pad_rows

    padded, m = pad_rows(data)
    xs_all = (jnp.asarray(padded) - params.mean) / params.std
    m = jnp.asarray(m, jnp.int32)
    state, xs_all = replicate((state, xs_all))
    chunk = lambda st, n: _flow_chunk(config, st, xs_all, m, n)
    state, metrics = run_chunks(state, chunk, config.num_steps, config.chunk_steps,
                                out_dir=out_dir, progress=progress, desc="flow")
    return state.params, metrics


def save_flow(path: str | Path, params: FlowParams, config: FlowConfig) -> Path:
    """Write params (npz of flattened leaves) and the config (json) into directory ``path``."""
    from flax.traverse_util import flatten_dict

    from unisafe_jax.io import atomic_save_npz, write_json

    path = Path(path)
    flat = flatten_dict({"net": params.net, "mean": params.mean, "std": params.std}, sep="/")
    atomic_save_npz(path / "flow_params.npz", **flat)
    write_json(path / "flow_config.json", dataclasses.asdict(config))
    return path


def load_flow(path: str | Path) -> tuple[FlowParams, FlowConfig]:
    from flax.traverse_util import unflatten_dict

    from unisafe_jax.checkpoints import check_shapes
    from unisafe_jax.config_io import config_from_dict
    from unisafe_jax.io import read_json, read_npz

    path = Path(path)
    config = config_from_dict(FlowConfig, read_json(path / "flow_config.json"), source=path / "flow_config.json")
    tree = unflatten_dict(read_npz(path / "flow_params.npz"), sep="/")
    params = FlowParams(net=tree.get("net", {}), mean=tree.get("mean"), std=tree.get("std"))
    expected = jax.eval_shape(lambda k: init_flow(config, k), jax.random.PRNGKey(0))
    check_shapes(params, expected, path / "flow_params.npz")
    return params, config
