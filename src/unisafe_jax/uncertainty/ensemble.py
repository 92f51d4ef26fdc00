"""Probabilistic ensemble of K next-latent predictors, stacked on a member axis and vmapped.

Member architecture (paper Table "Latent Predictor Architecture", ``d = d_in``)::

    d -> d -> 2d -> 3d -> d   (Linear, LayerNorm, ReLU each)   -> 2 d_out  (Linear: mean, log var)

Inputs are standardised with training-set statistics and outputs de-standardised, both held in
``EnsembleParams.norm`` (so a member predicts a diagonal Gaussian in the target's own units).
The log-variance (in standardised units) is soft-clamped into ``[min_logvar, max_logvar]``
(default [-40, 2]: the authors' log-std clamp [-20, 1]).

With ``compute_dtype='bfloat16'`` every matmul takes bf16 operands and accumulates in float32
(``preferred_element_type``); LayerNorm, the output head's result and the JRD stay float32.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from unisafe_jax.sharding import constrain_batch, replicate
from unisafe_jax.uncertainty.training import run_chunks

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
    """Ensemble latent predictor. Defaults: the authors' member MLP, K = 5."""

    num_members: int = 5
    d_in: int = 544 + 3
    d_out: int = 512
    hidden_mults: tuple[int, ...] = (1, 2, 3, 1)  # hidden widths = mult * d_in
    min_logvar: float = -40.0  # log-std -20
    max_logvar: float = 2.0  # log-std 1
    lr: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 256
    num_steps: int = 20_000
    chunk_steps: int = 500
    bootstrap: bool = False  # True: each member trains on its own bootstrap resample of the data (neither the
                             # paper nor the authors' code does; members differ by initialisation and batches)
    compute_dtype: str = "float32"  # or "bfloat16" (matmul operands; accumulation stays f32)
    pad_multiple: int = 0  # > 0: pad d_in and hidden widths up to a multiple (see pad_ensemble)
    unit_variance: bool = False  # train means only (MSE, the paper's TotalUncertainty ensemble)

    def __post_init__(self):
        if self.num_members < 1 or self.d_in < 1 or self.d_out < 1:
            raise ValueError(f"num_members, d_in, d_out must be >= 1: {self}")
        if self.compute_dtype not in _DTYPES:
            raise ValueError(f"compute_dtype must be one of {sorted(_DTYPES)}, got {self.compute_dtype!r}")
        if not self.min_logvar < self.max_logvar:
            raise ValueError("min_logvar must be < max_logvar")
        if self.batch_size < 1 or self.num_steps < 0 or self.chunk_steps < 1:
            raise ValueError("batch_size, chunk_steps must be >= 1 and num_steps >= 0")
        if self.pad_multiple < 0:
            raise ValueError("pad_multiple must be >= 0")

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(m * self.d_in for m in self.hidden_mults)

    def padded(self, n: int) -> int:
        m = self.pad_multiple
        return n if m <= 1 else -(-n // m) * m

    def flops_per_query(self) -> int:
        """Matmul FLOPs (2 x multiply-adds) of all K members for one input."""
        dims = (self.d_in,) + self.hidden + (2 * self.d_out,)
        return 2 * self.num_members * sum(a * b for a, b in zip(dims[:-1], dims[1:]))


class MaskedLayerNorm(nn.Module):
    """LayerNorm over the first ``width`` features of a zero-padded vector; pads stay 0."""

    width: int
    epsilon: float = 1e-6

    @nn.compact
    def __call__(self, h):
        n = h.shape[-1]
        mask = (jnp.arange(n) < self.width).astype(h.dtype)
        scale = self.param("scale", nn.initializers.ones, (n,))
        bias = self.param("bias", nn.initializers.zeros, (n,))
        mean = jnp.sum(h * mask, -1, keepdims=True) / self.width
        c = (h - mean) * mask
        var = jnp.sum(c * c, -1, keepdims=True) / self.width
        return (c * jax.lax.rsqrt(var + self.epsilon) * scale + bias) * mask


class GaussianMLP(nn.Module):
    """One member: x (B, d_in) -> (mean, logvar) each (B, d_out), in standardised units.

    With ``padded`` widths larger than ``hidden`` (tensor-core-friendly sizes) the extra units
    are exactly zero and LayerNorm statistics use the real units only: the same function.
    """

    hidden: tuple[int, ...]
    d_out: int
    min_logvar: float
    max_logvar: float
    dtype: Any = jnp.float32
    padded: tuple[int, ...] | None = None

    @nn.compact
    def __call__(self, x):
        dot = functools.partial(jax.lax.dot_general, preferred_element_type=jnp.float32)
        h = x
        widths = self.hidden if self.padded is None else self.padded
        for i, (width, real) in enumerate(zip(widths, self.hidden)):
            h = nn.Dense(width, dtype=self.dtype, dot_general=dot, name=f"Dense_{i}")(h)
            h = h.astype(jnp.float32)
            if width == real:
                h = nn.LayerNorm(dtype=jnp.float32, name=f"LayerNorm_{i}")(h)
            else:
                h = MaskedLayerNorm(real, name=f"LayerNorm_{i}")(h)
            h = nn.relu(h)
        out = nn.Dense(2 * self.d_out, dtype=self.dtype, dot_general=dot,
                       name=f"Dense_{len(widths)}")(h).astype(jnp.float32)
        mean, raw = jnp.split(out, 2, axis=-1)
        logvar = self.max_logvar - jax.nn.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + jax.nn.softplus(logvar - self.min_logvar)
        return mean, logvar


@flax.struct.dataclass
class EnsembleParams:
    """``members``: Flax params with a leading K axis; ``norm``: in/out standardisation."""

    members: Any
    norm: dict


def _module(config: EnsembleConfig) -> GaussianMLP:
    padded = tuple(config.padded(w) for w in config.hidden) if config.pad_multiple > 1 else None
    return GaussianMLP(config.hidden, config.d_out, config.min_logvar, config.max_logvar,
                       _DTYPES[config.compute_dtype], padded)


def _pad_input(config: EnsembleConfig, x):
    extra = config.padded(config.d_in) - config.d_in
    return x if extra == 0 else jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, extra)])


def inference_params(params: "EnsembleParams", config: EnsembleConfig) -> "EnsembleParams":
    """Store the matmul kernels in the compute dtype (bf16 halves the weight bytes a query reads:
    603 MB -> 301 MB at K = 5, d_in = 1543, the bound on batch-1 latency). Same outputs as the
    float32 params under ``config`` (the kernels are cast to bf16 before each matmul anyway)."""
    if config.compute_dtype == "float32":
        return params
    dt = _DTYPES[config.compute_dtype]
    members = {k: ({**v, "kernel": v["kernel"].astype(dt)} if k.startswith("Dense_") else v)
               for k, v in params.members.items()}
    return params.replace(members=members)


def pad_ensemble(params: "EnsembleParams", config: EnsembleConfig, multiple: int = 64):
    """Zero-pad d_in and hidden widths up to ``multiple`` (e.g. 1543 -> 1600): identical outputs,
    tensor-core-friendly matmul shapes. Returns (padded params, config with pad_multiple)."""
    if config.pad_multiple > 1:
        raise ValueError("params are already padded")
    new = dataclasses.replace(config, pad_multiple=multiple)
    dims_in = [new.padded(config.d_in)] + [new.padded(w) for w in config.hidden]
    dims_out = [new.padded(w) for w in config.hidden] + [2 * config.d_out]
    members = dict(params.members)
    for i, (din, dout) in enumerate(zip(dims_in, dims_out)):
        d = members[f"Dense_{i}"]
        kern, bias = d["kernel"], d["bias"]
        members[f"Dense_{i}"] = {
            "kernel": jnp.pad(kern, [(0, 0), (0, din - kern.shape[1]), (0, dout - kern.shape[2])]),
            "bias": jnp.pad(bias, [(0, 0), (0, dout - bias.shape[1])])}
        if i < len(config.hidden):
            ln = members[f"LayerNorm_{i}"]
            members[f"LayerNorm_{i}"] = {k: jnp.pad(v, [(0, 0), (0, dout - v.shape[1])]) for k, v in ln.items()}
    return params.replace(members=members), new


def fast_inference(params: "EnsembleParams", config: EnsembleConfig, multiple: int = 64,
                   dtype: str = "bfloat16") -> tuple["EnsembleParams", EnsembleConfig]:
    """Inference form of a trained ensemble: widths zero-padded to ``multiple`` (see
    :func:`pad_ensemble`; e.g. the Dubins d_in 547 -> 576) and matmuls in ``dtype`` with the
    kernels stored in it (f32 accumulation, LayerNorm and JRD in f32). Returns (params, config)
    for ``ensemble_apply*`` / ``uncertainty_pure``. On an H100 the padded bf16 form ran the K = 5,
    d_in = 1543 ensemble + JRD 2.7x faster than unpadded bf16 (1.55M vs 0.58M queries/s); the
    misaligned widths (1543, 4629, ...) are what keeps cuBLAS off its fast kernels."""
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
    if config.pad_multiple <= 1 and multiple > 1:
        params, config = pad_ensemble(params, config, multiple)
    config = dataclasses.replace(config, compute_dtype=dtype)
    return inference_params(params, config), config


def identity_norm(config: EnsembleConfig) -> dict:
    return {"in_mean": jnp.zeros(config.d_in), "in_std": jnp.ones(config.d_in),
            "out_mean": jnp.zeros(config.d_out), "out_std": jnp.ones(config.d_out)}


@functools.partial(jax.jit, static_argnums=0)
def _init_members(config: EnsembleConfig, key):
    keys = jax.random.split(key, config.num_members)
    x = jnp.zeros((1, config.padded(config.d_in)), jnp.float32)
    return jax.vmap(lambda k: _module(config).init(k, x)["params"])(keys)


def init_ensemble(config: EnsembleConfig, key, norm: dict | None = None) -> EnsembleParams:
    """K independently initialised members (one key each), stacked on axis 0."""
    members = _init_members(config, key)
    return EnsembleParams(members=members, norm=identity_norm(config) if norm is None else norm)


def _check_x(x, d, name):
    if x.ndim != 2 or x.shape[1] != d:
        raise ValueError(f"{name} must have shape (B, {d}), got {x.shape}")


def ensemble_apply_std(params: EnsembleParams, config: EnsembleConfig, x):
    """Standardised-space outputs: x (B, d_in) -> mean, logvar (K, B, d_out). A ``unit_variance``
    ensemble (means trained by MSE) has log-variance 0 here: its variance head is never trained."""
    x = _pad_input(config, (x - params.norm["in_mean"]) / params.norm["in_std"])
    module = _module(config)
    mean, logvar = jax.vmap(lambda p: module.apply({"params": p}, x))(params.members)
    if config.unit_variance:
        logvar = jnp.zeros_like(logvar)
    return mean, logvar


def ensemble_apply_logvar(params: EnsembleParams, config: EnsembleConfig, x):
    """x (B, d_in) -> mean (B, K, d_out), logvar (B, K, d_out) in target units."""
    x = jnp.asarray(x)
    _check_x(x, config.d_in, "x")
    return _apply_logvar(params, config, x)


@functools.partial(jax.jit, static_argnums=1)
def _apply_logvar(params: EnsembleParams, config: EnsembleConfig, x):
    mean, logvar = ensemble_apply_std(params, config, x)
    mean = params.norm["out_mean"] + params.norm["out_std"] * mean
    logvar = logvar + 2.0 * jnp.log(params.norm["out_std"])
    return jnp.swapaxes(mean, 0, 1), jnp.swapaxes(logvar, 0, 1)


def ensemble_apply(params: EnsembleParams, config: EnsembleConfig, x):
    """x (B, d_in) -> mean (B, K, d_out), var (B, K, d_out). All K members in one call."""
    mean, logvar = ensemble_apply_logvar(params, config, x)
    return mean, jnp.exp(logvar)


def gaussian_nll(mean, logvar, target):
    """Mean over batch and dims of the diagonal-Gaussian NLL (incl. 0.5 log 2 pi)."""
    return 0.5 * jnp.mean(jnp.square(target - mean) * jnp.exp(-logvar) + logvar + math.log(2 * math.pi))


# ----------------------------------------------------------------------------- training


@flax.struct.dataclass
class EnsembleTrainState:
    step: jax.Array
    params: EnsembleParams
    opt_state: Any
    key: jax.Array


def _optimizer(config: EnsembleConfig):
    return optax.adamw(config.lr, weight_decay=config.weight_decay)


def _check_data(inputs, targets, mask, config):
    inputs = np.asarray(inputs, np.float32)
    targets = np.asarray(targets, np.float32)
    if inputs.ndim != 2 or inputs.shape[1] != config.d_in:
        raise ValueError(f"inputs must have shape (M, d_in={config.d_in}), got {inputs.shape}")
    if targets.shape != (inputs.shape[0], config.d_out):
        raise ValueError(f"targets must have shape (M={inputs.shape[0]}, d_out={config.d_out}), "
                         f"got {targets.shape}")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (inputs.shape[0],):
            raise ValueError(f"mask must have shape (M={inputs.shape[0]},), got {mask.shape}")
        inputs, targets = inputs[mask.astype(bool)], targets[mask.astype(bool)]
    if inputs.shape[0] < 2:
        raise ValueError(f"need at least 2 valid training pairs, got {inputs.shape[0]}")
    for name, arr in (("inputs", inputs), ("targets", targets)):
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} contain NaN or inf on valid pairs")
    return inputs, targets


def data_norm(inputs, targets, min_std: float = 1e-3) -> dict:
    """Per-dimension mean / std of inputs and targets (std floored at ``min_std``)."""
    return {"in_mean": jnp.asarray(inputs.mean(0)), "in_std": jnp.asarray(np.maximum(inputs.std(0), min_std)),
            "out_mean": jnp.asarray(targets.mean(0)), "out_std": jnp.asarray(np.maximum(targets.std(0), min_std))}


def pad_rows(x: np.ndarray, minimum: int = 1024) -> tuple[np.ndarray, int]:
    """Rows of ``x`` padded (with copies of row 0) to the next power of two >= ``minimum`` -> (padded,
    valid count). Trainers sample only the first ``count`` rows, so runs whose data differ in size
    but round to the same power share one compilation (seeds of the Dubins pipeline do)."""
    m = int(x.shape[0])
    p = max(int(minimum), 1 << (m - 1).bit_length())
    if p == m:
        return x, m
    return np.concatenate([x, np.repeat(x[:1], p - m, 0)]), m


def _ensemble_loss(config: EnsembleConfig, members, norm, data, key):
    inputs, targets, boot_idx, m = data
    k_members = config.num_members
    module = _module(config)
    if boot_idx is None:  # one shared batch for every member
        idx = jax.random.randint(key, (1, config.batch_size), 0, m)
        idx = jnp.broadcast_to(idx, (k_members, config.batch_size))
    else:  # member k draws from its own bootstrap resample
        pos = jax.random.randint(key, (k_members, config.batch_size), 0, m)
        idx = jnp.take_along_axis(boot_idx, pos, axis=1)
    x = _pad_input(config, (inputs[idx] - norm["in_mean"]) / norm["in_std"])  # (K, B, d_in)
    y = (targets[idx] - norm["out_mean"]) / norm["out_std"]
    x, y = constrain_batch((x, y), axis=1)  # the minibatch split over devices (sharding.data_parallel)

    def member_loss(p, xk, yk):
        mean, logvar = module.apply({"params": p}, xk)
        if config.unit_variance:
            return 0.5 * jnp.mean(jnp.square(yk - mean))
        return gaussian_nll(mean, logvar, yk)

    return jnp.sum(jax.vmap(member_loss)(members, x, y))


@functools.partial(jax.jit, static_argnums=(0, 3))
def _train_chunk(config: EnsembleConfig, state: EnsembleTrainState, data, n: int):
    """n Adam steps in a ``lax.scan``; data = (inputs (P, d_in), targets (P, d_out), boot_idx | None,
    m: the number of valid rows, traced; rows past it are padding never drawn)."""
    opt = _optimizer(config)

    def step(state: EnsembleTrainState, _):
        key, sub = jax.random.split(state.key)
        loss, grads = jax.value_and_grad(functools.partial(_ensemble_loss, config))(
            state.params.members, state.params.norm, data, sub)
        updates, opt_state = opt.update(grads, state.opt_state, state.params.members)
        members = optax.apply_updates(state.params.members, updates)
        new = EnsembleTrainState(step=state.step + 1, params=state.params.replace(members=members),
                                 opt_state=opt_state, key=key)
        return new, loss / config.num_members

    return jax.lax.scan(step, state, None, length=n)


def make_chunk_fn(config: EnsembleConfig, inputs, targets, boot_idx, m=None):
    """``(state, n) -> (state, losses (n,))`` running n Adam steps (compiled once per shape)."""
    data = (inputs, targets, boot_idx, jnp.asarray(inputs.shape[0] if m is None else m, jnp.int32))
    return lambda state, n: _train_chunk(config, state, data, n)


def train_ensemble(config: EnsembleConfig, key, inputs, targets, mask=None,
                   out_dir: str | Path | None = None, progress: bool = True):
    """Fit the ensemble by Gaussian NLL. inputs (M, d_in), targets (M, d_out), mask (M,) or None.

    Returns (params, metrics). With ``out_dir`` the run checkpoints there every chunk and
    resumes from the newest checkpoint. Seeds reproduce.
    """
    inputs, targets = _check_data(inputs, targets, mask, config)
    k_init, k_boot, k_train = jax.random.split(key, 3)
    params = init_ensemble(config, k_init, data_norm(inputs, targets))
    m = inputs.shape[0]
    inputs, _ = pad_rows(inputs)
    targets, _ = pad_rows(targets)
    boot_idx = (jax.random.randint(k_boot, (config.num_members, inputs.shape[0]), 0, m) if config.bootstrap else None)
    opt_state = _optimizer(config).init(params.members)
    state = EnsembleTrainState(step=jnp.asarray(0, jnp.int32), params=params, opt_state=opt_state, key=k_train)
    state = replicate(state)
    chunk = make_chunk_fn(config, *replicate((jnp.asarray(inputs), jnp.asarray(targets), boot_idx)), m)
    state, metrics = run_chunks(state, chunk, config.num_steps, config.chunk_steps,
                                out_dir=out_dir, progress=progress, desc="ensemble")
    metrics["num_pairs"] = m
    return state.params, metrics


def save_ensemble(path: str | Path, params: EnsembleParams, config: EnsembleConfig) -> Path:
    """Write params (npz of flattened leaves) and the config (json) into directory ``path``."""
    from flax.traverse_util import flatten_dict

    from unisafe_jax.io import atomic_save_npz, write_json

    path = Path(path)
    flat = flatten_dict({"members": params.members, "norm": params.norm}, sep="/")
    atomic_save_npz(path / "ensemble_params.npz", **flat)
    write_json(path / "ensemble_config.json", dataclasses.asdict(config))
    return path


def load_ensemble(path: str | Path) -> tuple[EnsembleParams, EnsembleConfig]:
    from flax.traverse_util import unflatten_dict

    from unisafe_jax.checkpoints import check_shapes
    from unisafe_jax.config_io import config_from_dict
    from unisafe_jax.io import read_json, read_npz

    path = Path(path)
    config = config_from_dict(EnsembleConfig, read_json(path / "ensemble_config.json"),
                              source=path / "ensemble_config.json")
    tree = unflatten_dict(read_npz(path / "ensemble_params.npz"), sep="/")
    params = EnsembleParams(members=tree.get("members", {}), norm=tree.get("norm", {}))
    expected = jax.eval_shape(lambda k: init_ensemble(config, k), jax.random.PRNGKey(0))
    check_shapes(params, expected, path / "ensemble_params.npz")
    return params, config
