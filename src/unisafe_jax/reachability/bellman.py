"""Safety margins and the discounted safety Bellman target (DESIGN §2, Fisac et al. 2019).

Action-value form used by every solver here::

    y = (1 - gamma) * l' + gamma * min(l', V')      (non-terminal transition)
    y = l'                                           (terminal transition)

with ``l'`` the (augmented) margin of the *next* state and ``V'`` the bootstrap value of the next
state (``max_a' Q_targ`` for DDQN, the soft value for SAC). The uncertainty-aware margin is::

    l~(z, u) = min(l_z(z), kappa * g((eps - u) / s))

where ``u = D(z_prev, a)`` is the epistemic uncertainty of the transition *into* ``z``, ``eps`` the
calibrated threshold and ``s > 0`` the **score scale** of the uncertainty method (a robust spread of
its in-distribution calibration scores, :func:`score_scale`). Dividing by ``s`` makes the OOD term
scale-free: uncertainty methods whose scores differ by orders of magnitude (variance of means ~1e-3,
log |JRD| ~1, flow NLL ~1e2) all get an OOD term of the same size as ``l_z`` in [-1, 1], and
multiplying every score and ``eps`` by a constant leaves the margin unchanged. ``g`` (``form``):

    "saturating" (default)  clip(x, -1, 1): the paper's linear term, saturated at ``±kappa``, so an
                            OOD transition far above the threshold yields ``l~ = -kappa`` (the
                            paper's appendix "the OOD penalty ... yields l~ = -kappa < 0")
    "linear"                x: the paper's equation ``kappa (eps - u)`` in units of ``s``
    "wide"                  clip(x, -WIDE_FLOOR, 1): linear down to ``-WIDE_FLOOR kappa`` (5 score scales
                            above eps), the authors' "linear within a band": unlike "saturating", an
                            action further off the data still scores lower, so the critic -- and through
                            it the SAC actor -- keeps a gradient back toward ID actions (the default of
                            SAC in ``reachability.api``; issue 30)
    "step"                  sign(x) (+1 at x = 0): the authors' released Dubins code (the margin is
                            replaced by the penalty ``-kappa`` when ``u > eps``)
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


def return_target(reward: jax.Array, v_next: jax.Array, gamma, terminal: jax.Array) -> jax.Array:
    """The ordinary discounted-return target ``y = r + gamma (1 - terminal) V'``, shapes (B,) -> (B,).

    For task-policy learning in imagination (``SACConfig(target="return")``, the LOMPO baseline of
    ``unisafe_jax.offline_rl``); the safety filter never uses it. ``reward``: reward of the
    transition; ``v_next``: bootstrap value of the next state (a constant for the caller);
    ``terminal``: (B,) bool, no bootstrap where True (a time-limit truncation is not terminal)."""
    reward = jnp.asarray(reward)
    v_next = jnp.asarray(v_next)
    if reward.shape != v_next.shape:
        raise ValueError(f"return_target: reward {reward.shape} and v_next {v_next.shape} differ")
    terminal = jnp.broadcast_to(jnp.asarray(terminal, bool), reward.shape)
    return reward + gamma * jnp.where(terminal, 0.0, v_next)


OOD_FORMS = ("saturating", "linear", "step", "wide")
WIDE_FLOOR = 5.0     # "wide": the OOD term's floor, in units of kappa


def ood_margin(u: jax.Array, epsilon, kappa, scale=1.0, form: str = "linear") -> jax.Array:
    """The OOD term ``kappa * g((epsilon - u) / scale)``: positive in distribution (u < eps),
    negative for OOD transitions (see the module docstring for ``form``). Shapes broadcast."""
    if form not in OOD_FORMS:
        raise ValueError(f"unknown OOD term form {form!r}; choose one of {OOD_FORMS}")
    x = (epsilon - jnp.asarray(u)) / scale
    if form == "saturating":
        x = jnp.clip(x, -1.0, 1.0)
    elif form == "wide":
        x = jnp.clip(x, -WIDE_FLOOR, 1.0)
    elif form == "step":
        x = jnp.where(x >= 0, 1.0, -1.0).astype(x.dtype)
        x = jnp.where(jnp.isnan(u), jnp.nan, x)
    return kappa * x


def augmented_margin(l_z: jax.Array, u: jax.Array, epsilon, kappa, ood_mask=None, scale=1.0,
                     form: str = "saturating") -> jax.Array:
    """Uncertainty-aware margin ``min(l_z, kappa * g((epsilon - u) / scale))``, shapes (B,) -> (B,).

    l_z: known-failure margin of the state; u: uncertainty D(z_prev, a) of the transition into it;
    epsilon: calibrated OOD threshold (same units as ``u``); kappa > 0: size of the OOD term;
    scale > 0: the method's score scale (:func:`score_scale`, recorded by uncertainty training);
    form: ``saturating`` | ``linear`` | ``step`` | ``wide`` (module docstring). ood_mask: optional (B,) bool,
    True where the OOD term APPLIES; where False the margin is ``l_z`` alone (the privileged Dubins
    rule: no OOD penalty outside the box |x|,|y| > 1). A NaN ``u`` is treated as OOD, never as
    safe: its OOD term is ``-kappa`` (the paper's "l~ = -kappa").
    """
    l_z = jnp.asarray(l_z)
    u = jnp.asarray(u)
    if l_z.shape != u.shape:
        raise ValueError(f"augmented_margin: l_z {l_z.shape} and u {u.shape} differ")
    ood = ood_margin(u, epsilon, kappa, scale, form)
    ood = jnp.where(jnp.isnan(ood), -jnp.abs(jnp.asarray(kappa, ood.dtype)), ood)
    if ood_mask is not None:
        ood_mask = jnp.broadcast_to(jnp.asarray(ood_mask, bool), l_z.shape)
        ood = jnp.where(ood_mask, ood, jnp.inf)
    return jnp.minimum(l_z, ood)


def score_scale(scores) -> float:
    """Robust spread of in-distribution uncertainty scores: the interquartile range / 1.349 (the
    standard deviation for Gaussian scores), falling back to the standard deviation, then to
    ``1e-6 * max(1, |median|)`` when the scores are (nearly) constant. Non-finite scores are ignored.

    This is the ``s`` of :func:`augmented_margin`: it scales with the scores (``score_scale(c x) =
    |c| score_scale(x)``), so the OOD term does not depend on a method's units."""
    import numpy as np

    x = np.asarray(scores, np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        raise ValueError("score_scale: no finite scores")
    q25, q50, q75 = np.percentile(x, [25, 50, 75])
    s = (q75 - q25) / 1.349
    floor = 1e-6 * max(1.0, abs(q50))
    if not s > floor:
        s = float(np.std(x))
    return float(s) if s > floor else float(floor)


__all__ = ["safety_target", "return_target", "ood_margin", "augmented_margin", "score_scale", "OOD_FORMS", "WIDE_FLOOR"]
