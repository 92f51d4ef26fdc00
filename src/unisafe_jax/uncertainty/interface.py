"""One interface for every uncertainty method: ``u = fn(z (B, F), a (B, A)) -> (B,)``.

``make_uncertainty_fn(method, params, config)`` closes over trained parameters and returns a
jitted function; higher means more uncertain (more OOD). Methods and what they need:

    jrd            EnsembleParams, EnsembleConfig   log max(JRD, 1e-6) of the K member Gaussians
    jrd_abs        EnsembleParams, EnsembleConfig   log max(|JRD|, 1e-6): the authors' released code
    pairwise_cs    EnsembleParams, EnsembleConfig   log of the smooth minimum of the members' pairwise
                                                    Cauchy-Schwarz divergences (JRD's cross terms
                                                    without its log K ceiling; cauchy_schwarz.py)
    total          EnsembleParams, EnsembleConfig   variance of member means, averaged over dims
    max_aleatoric  EnsembleParams, EnsembleConfig   max_k ||Sigma_k||_F
    density_z      FlowParams, FlowConfig(dim=F)    -log p(z) under a neural spline flow
    density_za     FlowParams, FlowConfig(dim=F+A)  -log p(z, a)
    ensemble_rssm  world-model params, WorldModelConfig (ensemble_heads > 0)
                                                    variance of the K prior heads' means at (z, a),
                                                    averaged over dims (z = feat = [stoch, deter])

``make_uncertainty_fn_all_actions`` scores every candidate action at once:
``(z (B, F), actions (nA, A)) -> (B, nA)``.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

from unisafe_jax.uncertainty.baselines import max_aleatoric_from_logvar, total_variance
from unisafe_jax.uncertainty.cauchy_schwarz import log_pairwise_cs_from_logvar
from unisafe_jax.uncertainty.ensemble import EnsembleConfig, ensemble_apply_logvar
from unisafe_jax.uncertainty.flows import FlowConfig, flow_log_prob
from unisafe_jax.uncertainty.jrd import log_jrd_from_logvar

METHODS = ("jrd", "jrd_abs", "pairwise_cs", "total", "max_aleatoric", "density_z", "density_za", "ensemble_rssm")
ENSEMBLE_METHODS = ("jrd", "jrd_abs", "pairwise_cs", "total", "max_aleatoric")


def apply_in_chunks(fn: Callable, *arrays, batch: int):
    """``fn(*chunks)`` over the rows of ``arrays`` (each (B, ...), one B), ``batch`` rows per call, the last
    chunk padded with copies of its final row so that every call has one shape (one compilation for any
    B); the padded rows are dropped -> ``fn``'s rows concatenated, (B, ...) (numpy if every chunk's result
    is). ``B <= batch``: one call, unpadded."""
    import operator

    import numpy as np

    try:
        ok = not isinstance(batch, bool) and operator.index(batch) >= 1
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"apply_in_chunks: batch must be a positive int, got {batch!r}")
    batch = operator.index(batch)
    sizes = {a.shape[0] for a in arrays}
    if len(sizes) != 1:
        raise ValueError(f"apply_in_chunks: the arrays must have one number of rows, got {[a.shape[0] for a in arrays]}")
    n = sizes.pop()
    if n <= batch:
        return fn(*arrays)
    outs = []
    for s in range(0, n, batch):
        parts = [a[s:s + batch] for a in arrays]
        rows = parts[0].shape[0]
        if rows < batch:
            parts = [np.concatenate([p, np.broadcast_to(p[-1:], (batch - rows,) + p.shape[1:])])
                     if isinstance(p, np.ndarray) else
                     jnp.concatenate([p, jnp.broadcast_to(p[-1:], (batch - rows,) + p.shape[1:])]) for p in parts]
        outs.append(fn(*parts)[:rows])
    return (np.concatenate if all(isinstance(o, np.ndarray) for o in outs) else jnp.concatenate)(outs)


def score_in_batches(uncertainty, feat, action, batch: int = 4096):
    """``uncertainty.score`` (anything with ``score(z (B, F), a (B, A)) -> (B,)``) of latents (..., F)
    and actions (..., A) of any leading shape, ``batch`` rows at a time (:func:`apply_in_chunks`: one
    compiled shape) -> numpy float32 (...)."""
    import numpy as np

    feat, action = np.asarray(feat), np.asarray(action)
    f, a = feat.reshape(-1, feat.shape[-1]), action.reshape(-1, action.shape[-1])
    if f.shape[0] == 0:
        return np.zeros(feat.shape[:-1], np.float32)
    if f.shape[0] != a.shape[0]:
        raise ValueError(f"score_in_batches: {f.shape[0]} latents but {a.shape[0]} actions "
                         f"(feat {feat.shape}, action {action.shape})")
    # each chunk back to numpy: one chunk on the device at a time
    out = np.asarray(apply_in_chunks(lambda x, y: np.asarray(uncertainty.score(x, y)), f, a, batch=batch), np.float32)
    return out.reshape(feat.shape[:-1])


def _check_za(z, a):
    if z.ndim != 2 or a.ndim != 2 or z.shape[0] != a.shape[0]:
        raise ValueError(f"need z (B, F) and a (B, A) with the same B, got {z.shape} and {a.shape}")


def _raw_fn(method: str, params: Any, config: Any) -> Callable:
    if method not in METHODS:
        raise ValueError(f"unknown uncertainty method {method!r}; choose one of {list(METHODS)}")
    if method in ENSEMBLE_METHODS:
        if not isinstance(config, EnsembleConfig):
            raise TypeError(f"method {method!r} needs an EnsembleConfig, got {type(config).__name__}")

        def fn(z, a):
            x = jnp.concatenate([z, a.astype(z.dtype)], -1)
            mean, logvar = ensemble_apply_logvar(params, config, x)
            if method == "pairwise_cs":
                return log_pairwise_cs_from_logvar(mean, logvar)
            if method in ("jrd", "jrd_abs"):
                return log_jrd_from_logvar(mean, logvar, negative="abs" if method == "jrd_abs" else "floor")
            if method == "total":
                return total_variance(mean)
            return max_aleatoric_from_logvar(logvar)
        return fn
    if method in ("density_z", "density_za"):
        if not isinstance(config, FlowConfig):
            raise TypeError(f"method {method!r} needs a FlowConfig, got {type(config).__name__}")
        if method == "density_z":
            return lambda z, a: -flow_log_prob(params, config, z)
        return lambda z, a: -flow_log_prob(params, config, jnp.concatenate([z, a.astype(z.dtype)], -1))
    # ensemble_rssm
    from unisafe_jax.world_model import initial_state, prior_ensemble, stoch_dim

    if getattr(config, "ensemble_heads", 0) <= 0:
        raise ValueError("ensemble_rssm needs a world model trained with ensemble_heads > 0")
    s = stoch_dim(config)

    def fn(z, a):
        if z.shape[-1] != s + config.deter:
            raise ValueError(f"z must be feat = [stoch, deter] of size {s + config.deter}, got {z.shape[-1]}")
        state = initial_state(config, z.shape[:-1]).replace(stoch=z[..., :s], deter=z[..., s:])
        mean, _ = prior_ensemble(params, config, state, a)  # (K, B, S)
        return total_variance(jnp.swapaxes(mean, 0, 1))
    return fn


@functools.lru_cache(maxsize=64)
def jitted_pure(method: str, config: Any) -> Callable:
    """``jax.jit(uncertainty_pure(method, config))``, one per (method, config): every scorer built
    for the same method and configuration shares one compiled function."""
    return jax.jit(uncertainty_pure(method, config))


@functools.lru_cache(maxsize=64)
def _jitted_all_actions(method: str, config: Any) -> Callable:
    pure = uncertainty_pure(method, config)

    @jax.jit
    def all_actions(p, z, actions):
        b, na = z.shape[0], actions.shape[0]
        zz = jnp.broadcast_to(z[:, None, :], (b, na, z.shape[1])).reshape(b * na, z.shape[1])
        aa = jnp.broadcast_to(actions[None], (b, na, actions.shape[1])).reshape(b * na, actions.shape[1])
        return pure(p, zz, aa).reshape(b, na)
    return all_actions


def make_uncertainty_fn(method: str, params: Any, config: Any) -> Callable:
    """Jitted ``u(z (B, F), a (B, A)) -> (B,)`` for ``method`` (see the module docstring).

    The parameters are passed to the compiled function as arguments, not baked in as constants."""
    jitted = jitted_pure(method, config)

    def u(z, a):
        z = jnp.asarray(z, jnp.float32)
        a = jnp.asarray(a, jnp.float32)
        _check_za(z, a)
        return jitted(params, z, a)
    return u


def make_uncertainty_fn_all_actions(method: str, params: Any, config: Any) -> Callable:
    """Jitted ``u(z (B, F), actions (nA, A)) -> (B, nA)``: every candidate action for every z."""
    all_actions = _jitted_all_actions(method, config)

    def u(z, actions):
        z = jnp.asarray(z, jnp.float32)
        actions = jnp.asarray(actions, jnp.float32)
        if z.ndim != 2 or actions.ndim != 2:
            raise ValueError(f"need z (B, F) and actions (nA, A), got {z.shape} and {actions.shape}")
        return all_actions(params, z, actions)
    return u


def uncertainty_pure(method: str, config: Any) -> Callable:
    """Pure ``u(params, z (B, F), a (B, A)) -> (B,)`` with the parameters passed in (traced, not
    baked into the compiled function as constants: ensembles are tens of MB)."""
    _raw_fn(method, None, config)  # validates the method and the config type now, not at first call
    return lambda params, z, a: _raw_fn(method, params, config)(z, a.astype(z.dtype))


def load_uncertainty_params(out_dir, world_model_dir=None, fast: bool = False) -> dict[str, Any]:
    """Parameters of a ``train_uncertainty`` run: ``{"method", "params", "config", "epsilon_hat",
    "score_scale", "report"}`` (``score_scale``: 1.0 for runs made before it was recorded) (``ensemble_rssm``: the world model's params and config). ``fast``: ensembles in
    their padded-bf16 inference form (:func:`~unisafe_jax.uncertainty.ensemble.fast_inference`);
    epsilon_hat stays the float32 calibration's (check the flips it causes on your data)."""
    from pathlib import Path

    from unisafe_jax.io import read_json
    from unisafe_jax.uncertainty.ensemble import load_ensemble
    from unisafe_jax.uncertainty.flows import load_flow

    out_dir = Path(out_dir)
    info = read_json(out_dir / "uncertainty.json")
    method = info["method"]
    if method in ENSEMBLE_METHODS:
        params, config = load_ensemble(out_dir / "params")
        if fast:
            from unisafe_jax.uncertainty.ensemble import fast_inference
            params, config = fast_inference(params, config)
    elif method in ("density_z", "density_za"):
        params, config = load_flow(out_dir / "params")
    else:
        from unisafe_jax.world_model import load_world_model

        params, config = load_world_model(world_model_dir or info["world_model"])
    # on the default device once: numpy leaves would be copied to the device on every scoring call (on
    # an H100, the evaluation grid pass in 256-latent chunks took 1.28 s with numpy parameters, 0.13 s with
    # device arrays; benchmarks.bench_grid_uncertainty)
    params = jax.device_put(params)
    return {"method": method, "params": params, "config": config, "epsilon_hat": info["epsilon_hat"],
            "score_scale": float(info.get("score_scale", 1.0)), "report": info}


def load_uncertainty(out_dir, world_model_dir=None) -> dict[str, Any]:
    """Load what ``experiments.train_uncertainty`` wrote in ``out_dir``.

    Returns ``{"method", "epsilon_hat", "fn" (z, a) -> (B,), "fn_all_actions" (z, actions) -> (B, nA),
    "report"}``. ``ensemble_rssm`` needs ``world_model_dir`` (default: the one recorded in the run).
    """
    run = load_uncertainty_params(out_dir, world_model_dir)
    method, params, config = run["method"], run["params"], run["config"]
    return {"method": method, "epsilon_hat": run["epsilon_hat"], "report": run["report"],
            "fn": make_uncertainty_fn(method, params, config),
            "fn_all_actions": make_uncertainty_fn_all_actions(method, params, config)}
