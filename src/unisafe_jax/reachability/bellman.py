"""Safety margins and the discounted safety Bellman target (DESIGN §2, Fisac et al. 2019).

Action-value form used by every solver here::

    y = (1 - gamma) * l' + gamma * min(l', V')      (non-terminal transition)
    y = l'                                           (terminal transition)

with ``l'`` the (augmented) margin of the *next* state and ``V'`` the bootstrap value of the next
state (``max_a' Q_targ`` for DDQN, the soft value for SAC). The uncertainty-aware margin is::

    l~(z, u) = min(l_z(z), kappa * (eps - u))

where ``u = D(z_prev, a)`` is the epistemic uncertainty of the transition *into* ``z``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def safety_target(margin_next: jax.Array, v_next: jax.Array, gamma, terminal: jax.Array) -> jax.Array:
    """Discounted safety Bellman target, shapes (B,) -> (B,).

    margin_next: l(z') of the next (augmented) state; v_next: bootstrap value of z' (treated as a
    constant by the caller: wrap it in ``stop_gradient``); gamma: scalar in [0, 1];
    terminal: (B,) bool, True where the episode truly ended (then ``y = l'``). A time-limit
    truncation is NOT terminal: it bootstraps.
    """
    margin_next = jnp.asarray(margin_next)
    v_next = jnp.asarray(v_next)
    if margin_next.shape != v_next.shape:
        raise ValueError(f"safety_target: margin_next {margin_next.shape} and v_next {v_next.shape} differ")
    terminal = jnp.broadcast_to(jnp.asarray(terminal, bool), margin_next.shape)
    y = (1.0 - gamma) * margin_next + gamma * jnp.minimum(margin_next, v_next)
    return jnp.where(terminal, margin_next, y)


def ood_margin(u: jax.Array, epsilon, kappa) -> jax.Array:
    """``kappa * (epsilon - u)``: positive in distribution (u < eps), negative for OOD transitions."""
    return kappa * (epsilon - jnp.asarray(u))


def augmented_margin(l_z: jax.Array, u: jax.Array, epsilon, kappa, ood_mask=None,
                     ood_clip: float | None = None) -> jax.Array:
    """Uncertainty-aware margin ``min(l_z, kappa * (epsilon - u))``, shapes (B,) -> (B,).

    l_z: known-failure margin of the state; u: uncertainty D(z_prev, a) of the transition into it;
    epsilon: calibrated OOD threshold (same units as ``u``, e.g. log-JRD); kappa > 0: OOD penalty
    slope. ood_mask: optional (B,) bool, True where the OOD term APPLIES; where False the margin is
    ``l_z`` alone (the privileged Dubins rule: no OOD penalty outside the box |x|,|y| > 1).
    ood_clip: optional bound, the OOD term is clipped to ``[-ood_clip, ood_clip]`` (the authors'
    manipulation margin saturates it). A NaN ``u`` is treated as OOD, never as safe: its OOD term
    is ``-ood_clip`` (or ``-kappa`` without a clip, the paper's "l~ = -kappa").
    """
    l_z = jnp.asarray(l_z)
    u = jnp.asarray(u)
    if l_z.shape != u.shape:
        raise ValueError(f"augmented_margin: l_z {l_z.shape} and u {u.shape} differ")
    ood = ood_margin(u, epsilon, kappa)
    if ood_clip is not None:
        ood = jnp.clip(ood, -ood_clip, ood_clip)
    floor = -ood_clip if ood_clip is not None else -jnp.abs(jnp.asarray(kappa, ood.dtype))
    ood = jnp.where(jnp.isnan(ood), floor, ood)
    if ood_mask is not None:
        ood_mask = jnp.broadcast_to(jnp.asarray(ood_mask, bool), l_z.shape)
        ood = jnp.where(ood_mask, ood, jnp.inf)
    return jnp.minimum(l_z, ood)


__all__ = ["safety_target", "ood_margin", "augmented_margin"]
