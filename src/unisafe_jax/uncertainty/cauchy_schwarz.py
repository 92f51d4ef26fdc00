"""Pairwise Cauchy-Schwarz divergence of the ensemble members: a JRD that does not saturate.

The quadratic-Renyi JRD of K Gaussians (:mod:`unisafe_jax.uncertainty.jrd`) is built from the
overlaps ``D_ij = int p_i p_j``. Split its mixture term into the members' own overlaps and the
cross terms: with ``B_ij = -log(D_ij / sqrt(D_ii D_jj))``, the Cauchy-Schwarz divergence of
members i and j (closed form for diagonal Gaussians, ``s = log var``)::

    B_ij = 1/2 sum_d [ log cosh((s_i,d - s_j,d) / 2) + (mu_i,d - mu_j,d)^2 / (var_i,d + var_j,d) ]

JRD is bounded by log K: once every ``B_ij`` is large the cross terms vanish and JRD sits at its
ceiling whatever the members' disagreement (plus a term from how much their total log-variances
differ). With 512-dim latent targets that are a deterministic function of the input (the GRU
state ``deter_{t+1}``), trained members are "far apart" in this sense already in distribution
(quick Dubins OOD-only model: median B_ij ~ 70 nats), so log JRD ranks transitions by variance
disagreement alone (band-entering AUROC 0.57 there) while the cross terms still carry the signal.

The score here keeps the cross terms and drops the saturation: a smooth minimum over the pairs,

    S = -log( mean_{i<j} exp(-B_ij) )   (>= 0; 0 iff all members coincide; ~ min_ij B_ij when large)

returned in log space, ``log max(S, floor)``, like :func:`log_jrd`. It removes aleatoric noise the
way JRD does (a pair with equal means and equal variances has ``B = 0`` however large the
variances) and needs the same member means and log-variances. It is **not** a means-only score:
the ``log cosh`` term counts the members' disagreement about their variances too (equal means,
variances 1e-4 and 1 in one dimension: ``B = 1/2 log cosh(log(1e4) / 2) ~ 1.96``), as JRD does --
but without JRD's sign problem (JRD of that pair is -0.954) or its ``log K`` ceiling.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from unisafe_jax.uncertainty.jrd import DEFAULT_FLOOR, LOGVAR_LIMIT, _check, pair_divergence


def pairwise_cs_from_logvar(mean, logvar):
    """Cauchy-Schwarz divergence of every member pair i < j: (..., K, D) -> (..., K (K - 1) / 2)."""
    mean, logvar = jnp.asarray(mean), jnp.asarray(logvar)
    _check(mean, "logvar", logvar)
    return _pairs(mean, logvar)


@jax.jit
def _pairs(mean, logvar):
    dtype = jnp.result_type(mean.dtype, logvar.dtype, jnp.float32)
    s = jnp.clip(logvar.astype(dtype), -LOGVAR_LIMIT, LOGVAR_LIMIT)
    return pair_divergence(mean.astype(dtype), s)


def log_pairwise_cs_from_logvar(mean, logvar, floor: float = DEFAULT_FLOOR):
    """``log max(S, floor)`` with ``S = -log mean_{i<j} exp(-B_ij)``: (..., K, D) -> (...).

    K = 1 has no pairs and returns ``log(floor)``.
    """
    if not floor > 0:
        raise ValueError(f"floor must be > 0, got {floor}")
    mean, logvar = jnp.asarray(mean), jnp.asarray(logvar)
    _check(mean, "logvar", logvar)
    return _log_smooth_min(mean, logvar, float(floor))


@functools.partial(jax.jit, static_argnums=2)
def _log_smooth_min(mean, logvar, floor):
    k = mean.shape[-2]
    if k == 1:
        return jnp.full(mean.shape[:-2], math.log(floor), jnp.result_type(mean.dtype, jnp.float32))
    b = _pairs(mean, logvar)
    s = math.log(b.shape[-1]) - jax.nn.logsumexp(-b, axis=-1)
    return jnp.log(jnp.maximum(s, floor))


def log_pairwise_cs(mean, var, floor: float = DEFAULT_FLOOR):
    """:func:`log_pairwise_cs_from_logvar` from variances (``var > 0``): (..., K, D) -> (...)."""
    var = jnp.asarray(var)
    tiny = jnp.finfo(jnp.result_type(var.dtype, jnp.float32)).tiny
    return log_pairwise_cs_from_logvar(mean, jnp.log(jnp.maximum(var, tiny)), floor)


__all__ = ["pairwise_cs_from_logvar", "log_pairwise_cs_from_logvar", "log_pairwise_cs"]
