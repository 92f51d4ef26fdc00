"""Uncertainty scores of the paper's baselines, from ensemble outputs (plain arrays).

    total_variance   TotalUncertainty: variance over the K members of their means, averaged
                     over the D output dims (population variance, ddof = 0)
    max_aleatoric    MaxAleatoric: max_k ||Sigma_k||_F = max_k sqrt(sum_d var_k,d^2)

Both take (..., K, D) and return (...). EnsembleRSSM uses :func:`total_variance` on the means of
the world model's K prior heads; DensityEst is in :mod:`unisafe_jax.uncertainty.flows`.
"""

from __future__ import annotations

import jax.numpy as jnp


def _check(x, name):
    if x.ndim < 2:
        raise ValueError(f"{name} must have shape (..., K, D), got {x.shape}")


def total_variance(mean):
    """Mean over dims of the across-member variance of the means: (..., K, D) -> (...)."""
    mean = jnp.asarray(mean, jnp.float32)
    _check(mean, "mean")
    return jnp.mean(jnp.var(mean, axis=-2), axis=-1)


def max_aleatoric(var):
    """max_k of the Frobenius norm of diag(var_k): (..., K, D) -> (...)."""
    var = jnp.asarray(var, jnp.float32)
    _check(var, "var")
    return jnp.max(jnp.sqrt(jnp.sum(jnp.square(var), axis=-1)), axis=-1)


def max_aleatoric_from_logvar(logvar):
    """Same as :func:`max_aleatoric`, overflow-safe: log-sum-exp of 2 log var."""
    import jax

    logvar = jnp.asarray(logvar, jnp.float32)
    _check(logvar, "logvar")
    return jnp.max(jnp.exp(0.5 * jax.nn.logsumexp(2.0 * logvar, axis=-1)), axis=-1)
