"""Closed-form quadratic-Renyi Jensen divergence (JRD) of K diagonal Gaussians.

With ``Phi_ij = Sigma_i + Sigma_j`` and ``Delta_ij = mu_i - mu_j`` (Wang et al. 2009)::

    D_ij   = |2 pi Phi_ij|^{-1/2} exp(-1/2 Delta_ij^T Phi_ij^{-1} Delta_ij)  (= int p_i p_j)
    H_mix  = -log( (1/K^2) sum_ij D_ij )          quadratic Renyi entropy of the mixture
    H_comp = -(1/K) sum_i log D_ii                mean quadratic Renyi entropy of the members
    JRD    = H_mix - H_comp

Numerics. ``H_mix`` and ``H_comp`` are each O(D |log var|) (thousands at D = 512 with tiny
variances) while JRD may be O(1e-3), so subtracting them in float32 loses everything. We
instead write ``log D_ij = (c_i + c_j)/2 - B_ij`` with ``c_i = log D_ii`` and the
Bhattacharyya-type term

    B_ij = 1/2 sum_d [ log cosh((s_i,d - s_j,d)/2) + Delta_ij,d^2 / Phi_ij,d ] >= 0,

(``s = log var``), so that ``JRD = -log((1/K^2) sum_ij exp(a_ij))`` with
``a_ij = (delta_i + delta_j)/2 - B_ij`` and ``delta_i = c_i - mean_k c_k``, computed per dimension
from log-variance differences: no large cancelling terms remain. The sum is a logsumexp;
when every ``|a_ij|`` is small the equivalent ``-log1p(mean_ij expm1(a_ij))`` is used, which keeps
relative accuracy for JRD down to ~1e-7.

Sign. JRD is >= 0 when all members share one covariance (then ``delta = 0``), but for
alpha = 2 it is *not* non-negative in general: members with equal means and different
variances give JRD < 0 (e.g. 1-D, var 1e-4 and 1: JRD = -0.954). :func:`jrd` returns the signed
value; :func:`log_jrd` returns ``log(max(JRD, floor))`` with ``floor = 1e-6`` by default, i.e.
every transition whose members agree to within 1e-6 nats (or whose JRD is negative) scores
``log(1e-6) ~ -13.8``. Conformal calibration is rank based, so the floor only merges the
lowest-uncertainty transitions into one value; it can never raise a score above a threshold.

Log-variances are clipped to ``[-LOGVAR_LIMIT, LOGVAR_LIMIT]`` (variances in [1e-30, 1e30]) so that
every intermediate stays finite in float32.

Bounds: JRD <= log K always (the off-diagonal terms only add to the mixture's collision
probability, and logsumexp(delta) >= log K since sum(delta) = 0); with a shared covariance it lies
in [0, log K] and reaches log K once the members are mutually far apart. In high dimension a
small per-dim disagreement of the members' log-variances (e.g. 0.05 over 512 dims) already makes
JRD negative, i.e. floored.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

LOGVAR_LIMIT = 69.0  # |log var| <= 69, i.e. variances in ~[1e-30, 1e30]
DEFAULT_FLOOR = 1e-6
_SMALL_A = 0.5  # use the expm1/log1p form when max |a_ij| < _SMALL_A


def _check(mean, var_name, other):
    if mean.ndim < 2:
        raise ValueError(f"mean must have shape (..., K, D), got {mean.shape}")
    if other.shape != mean.shape:
        raise ValueError(f"mean shape {mean.shape} != {var_name} shape {other.shape}")
    if mean.shape[-2] < 1 or mean.shape[-1] < 1:
        raise ValueError(f"need K >= 1 members and D >= 1 dims, got shape {mean.shape}")


def _logcosh_half(x):
    """log cosh(x / 2), stable for large |x|."""
    ax = jnp.abs(0.5 * x)
    return ax + jnp.log1p(0.5 * jnp.expm1(-2.0 * ax))  # exactly 0 at x = 0


def pair_divergence(mean, s):
    """``B_ij`` of every member pair i < j (``np.triu_indices(K, 1)`` order): (..., K, D) -> (..., P).

    ``s`` are clipped log-variances. ``B_ij = -log(D_ij / sqrt(D_ii D_jj))`` is the Cauchy-Schwarz
    divergence of members i and j (see :mod:`unisafe_jax.uncertainty.cauchy_schwarz`).
    """
    k = mean.shape[-2]
    ii, jj = np.triu_indices(k, 1)  # static pairs i < j
    mi, mj = mean[..., ii, :], mean[..., jj, :]
    si, sj = s[..., ii, :], s[..., jj, :]
    ds = si - sj
    smax = jnp.maximum(si, sj)
    # Delta^2 / (e^si + e^sj) = Delta^2 e^-smax / (1 + e^-|ds|)
    maha = jnp.square(mi - mj) * jnp.exp(-smax) / (1.0 + jnp.exp(-jnp.abs(ds)))
    return 0.5 * jnp.sum(_logcosh_half(ds) + maha, axis=-1)


def jrd_from_logvar(mean, logvar):
    """Signed JRD of K diagonal Gaussians; ``mean``, ``logvar``: (..., K, D) -> (...)."""
    mean = jnp.asarray(mean)
    logvar = jnp.asarray(logvar)
    _check(mean, "logvar", logvar)
    return _jrd_core(mean, logvar)


@jax.jit
def _jrd_core(mean, logvar):
    dtype = jnp.result_type(mean.dtype, logvar.dtype, jnp.float32)
    mean = mean.astype(dtype)
    s = jnp.clip(logvar.astype(dtype), -LOGVAR_LIMIT, LOGVAR_LIMIT)
    k = mean.shape[-2]
    if k == 1:
        return jnp.zeros(mean.shape[:-2], dtype)
    # delta_i = c_i - mean_k c_k, c_i = -1/2 sum_d (log 2 + s_i,d)
    # differences to member 0 first, so that identical members give exactly delta = 0
    rel = s - s[..., :1, :]
    delta = -0.5 * jnp.sum(rel - jnp.mean(rel, axis=-2, keepdims=True), axis=-1)  # (..., K)
    ii, jj = np.triu_indices(k, 1)  # static pairs i < j
    b = pair_divergence(mean, s)  # (..., P)
    a_off = 0.5 * (delta[..., ii] + delta[..., jj]) - b  # (..., P)
    a_all = jnp.concatenate([delta, a_off, a_off], axis=-1)  # all K^2 ordered pairs
    log_k2 = 2.0 * math.log(k)
    big = log_k2 - jax.nn.logsumexp(a_all, axis=-1)
    a_clip = jnp.minimum(a_all, _SMALL_A)
    small = -jnp.log1p(jnp.mean(jnp.expm1(a_clip), axis=-1))
    use_small = jnp.max(jnp.abs(a_all), axis=-1) < _SMALL_A
    return jnp.where(use_small, small, big)


def jrd(mean, var):
    """Signed JRD of K diagonal Gaussians; ``mean``, ``var`` (variances): (..., K, D) -> (...)."""
    var = jnp.asarray(var)
    mean = jnp.asarray(mean)
    _check(mean, "var", var)
    return _jrd_var(mean, var)


@jax.jit
def _jrd_var(mean, var):
    tiny = jnp.finfo(jnp.result_type(var.dtype, jnp.float32)).tiny
    return _jrd_core(mean, jnp.log(jnp.maximum(var, tiny)))


NEGATIVE = ("floor", "abs")


def _check_opts(floor, negative):
    if not floor > 0:
        raise ValueError(f"floor must be > 0, got {floor}")
    if negative not in NEGATIVE:
        raise ValueError(f"negative must be one of {NEGATIVE}, got {negative!r}")


def log_jrd_from_logvar(mean, logvar, floor: float = DEFAULT_FLOOR, negative: str = "floor"):
    """:func:`log_jrd` from log-variances; (..., K, D) -> (...)."""
    _check_opts(floor, negative)
    return _floor_log(jrd_from_logvar(mean, logvar), floor, negative == "abs")


def log_jrd(mean, var, floor: float = DEFAULT_FLOOR, negative: str = "floor"):
    """``log(max(JRD, floor))`` of K diagonal Gaussians (the OOD score).

    mean, var: (..., K, D) member means and variances (any leading batch dims, e.g.
    samples x candidate actions). Returns (...). See the module docstring for the floor.
    ``negative='abs'`` returns ``log(max(|JRD|, floor))`` instead, as the authors' released code
    does (``jrd.abs()`` then log): there a negative JRD (members disagreeing about their
    *variances*) also counts as uncertainty; a positive JRD never exceeds log K, so the authors'
    log-space thresholds of ~3.5-4 can only come from that negative branch.
    """
    _check_opts(floor, negative)
    return _floor_log(jrd(mean, var), floor, negative == "abs")


@functools.partial(jax.jit, static_argnums=2)
def _floor_log(x, floor, use_abs: bool):
    return jnp.log(jnp.maximum(jnp.abs(x) if use_abs else x, floor))
