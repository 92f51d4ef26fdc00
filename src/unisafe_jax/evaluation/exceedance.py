"""How often transitions score above eps_hat -- through the posterior and in imagination -- and the
safety value that rate implies (issue 30; DESIGN §6).

eps_hat is a per-trajectory (1 - alpha_trans) quantile, so by design up to ``alpha_trans`` of an ID
trajectory's transitions may score above it. The safety value is a discounted *minimum* over time,
so what matters for the value is the rate at which the transitions the solver imagines exceed
eps_hat. :func:`exceedance_rates` measures, on held-out ID trajectories:

(a) ``posterior``: the transitions ``u(z_t, a_t)`` scored on posterior means (the kind eps_hat is
    calibrated on; ~ alpha_trans or below), and on posterior samples (``posterior_sample``);
(b) ``imagined_sample``: the same trajectories' own actions imagined open loop from the posterior
    mean at step ``context - 1`` with prior SAMPLES (what ``latent_env(sample=True)`` feeds SAC);
(c) ``imagined_mean``: the same with prior MEANS (``sample=False``);

each per imagination step ``k = 1..H`` (step k scores the k-th transition of the rollout,
``u(z_{k-1}, a_{k-1})`` with ``z_0`` the posterior start, as :func:`~unisafe_jax.reachability.
imagination.latent_env` scores it), the overall share, and the share of rollouts (windows) that
cross eps_hat at least once.

:func:`toy_value` is the value fixed point of the toy model in which each transition's margin is
``m_fail`` (-kappa: an exceedance) with probability ``p_k`` and ``m_safe`` otherwise, independently
of the state (the critic cannot predict it), under the discounted safety Bellman target
``y = (1 - gamma) l' + gamma min(l', V')``:

    terminal horizon H (the episode ends at step H; target at step H is l' alone):
        V_H = E[l_H],  V_k = E[(1 - gamma) l_k + gamma min(l_k, V_{k+1})],  value = V_1
    bootstrapped time limit (horizon None, i.i.d. rate p): the stationary V = E[(1-gamma) l + gamma min(l, V)]

:func:`tolerated_rate` is the largest i.i.d. rate p with ``value > delta`` (bisection; the value is
decreasing in p). Closed form of the stationary case with ``m_safe = 1``, ``m_fail = -1``:
``V = ((1 - p)(1 - gamma) - p) / (1 - gamma (1 - p))``, so ``V > delta`` needs
``p < (1 - gamma)(1 - delta) / (2 - gamma + delta gamma)`` (8.2e-5 at gamma = 0.9999, delta = 0.1).
"""

from __future__ import annotations

import numpy as np

from unisafe_jax.uncertainty.interface import score_in_batches


def toy_value(p, gamma: float, horizon: int | None = None, m_safe: float = 1.0, m_fail: float = -1.0) -> float:
    """The toy model's value at the start of an imagined episode (module docstring).

    p: exceedance rate, a scalar, or (horizon only) per-step rates (H,) for steps 1..H. gamma in
    [0, 1). horizon: None for the bootstrapped (infinite-horizon) fixed point, else H >= 1 terminal
    steps. m_safe > m_fail: the margins of a non-exceeding / exceeding transition."""
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"toy_value: gamma must be in [0, 1), got {gamma}")
    if not m_safe > m_fail:
        raise ValueError(f"toy_value: m_safe {m_safe} must exceed m_fail {m_fail}")
    p = np.asarray(p, np.float64)
    if np.any((p < 0) | (p > 1)) or not np.all(np.isfinite(p)):
        raise ValueError(f"toy_value: rates must be in [0, 1], got {p}")
    step = lambda q, v: (1 - q) * ((1 - gamma) * m_safe + gamma * min(m_safe, v)) + \
        q * ((1 - gamma) * m_fail + gamma * min(m_fail, v))
    if horizon is None:
        if p.ndim:
            raise ValueError("toy_value: per-step rates need a horizon")
        v = m_safe   # the map is a gamma-contraction: iterate to the fixed point
        for _ in range(100_000):
            nv = step(float(p), v)
            if abs(nv - v) < 1e-12:
                return float(nv)
            v = nv
        # slow convergence (gamma near 1): solve the linear piece m_fail <= V <= m_safe exactly
        q = float(p)
        return float(((1 - q) * (1 - gamma) * m_safe + q * m_fail) / (1 - gamma * (1 - q)))
    if horizon < 1:
        raise ValueError(f"toy_value: horizon must be >= 1, got {horizon}")
    rates = np.broadcast_to(p, (horizon,)) if p.ndim == 0 else p
    if rates.shape != (horizon,):
        raise ValueError(f"toy_value: {rates.shape[0]} per-step rates for horizon {horizon}")
    v = (1 - rates[-1]) * m_safe + rates[-1] * m_fail          # the last step: the margin alone
    for q in rates[-2::-1]:
        v = step(float(q), v)
    return float(v)


def tolerated_rate(gamma: float, delta: float, horizon: int | None = None, m_safe: float = 1.0,
                   m_fail: float = -1.0) -> float:
    """The largest i.i.d. exceedance rate p whose :func:`toy_value` stays above ``delta`` (0 when
    even p = 0 does not)."""
    if toy_value(0.0, gamma, horizon, m_safe, m_fail) <= delta:
        return 0.0
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if toy_value(mid, gamma, horizon, m_safe, m_fail) > delta:
            lo = mid
        else:
            hi = mid
    return float(lo)


def _rates(above: np.ndarray, valid: np.ndarray) -> dict:
    """above, valid: (N, H) bool -> per-step share, overall share, share of windows crossing once."""
    n_step = valid.sum(0)
    per_step = np.where(n_step > 0, (above & valid).sum(0) / np.maximum(n_step, 1), np.nan)
    any_valid = valid.any(1)
    crossed = (above & valid).any(1)
    return {"per_step": [None if not np.isfinite(x) else float(x) for x in per_step],
            "overall": float((above & valid).sum() / max(valid.sum(), 1)),
            "crossed_once": float(crossed[any_valid].mean()) if any_valid.any() else None,
            "transitions": int(valid.sum())}


def exceedance_rates(world_model, uncertainty, traj, key, *, context: int = 5, horizon: int = 20,
                     epsilon: float | None = None, max_trajectories: int | None = None, policy=None) -> dict:
    """Shares of transitions above eps_hat on ID trajectories ``traj`` (module docstring).

    world_model: a :class:`~unisafe_jax.world_model.WorldModel`; uncertainty: a calibrated
    :class:`~unisafe_jax.uncertainty.Uncertainty` (``epsilon`` overrides its eps_hat); traj:
    held-out ID Trajectories; context >= 1 steps observed before imagining; horizon >= 1 imagined
    transitions. Trajectories shorter than ``context + 1`` steps are skipped; longer windows are
    masked past each trajectory's end. Returns {"posterior", "posterior_sample", "imagined_sample",
    "imagined_mean"} each ``{"per_step" (H,), "overall", "crossed_once", "transitions"}``, plus
    ``posterior_all`` (every transition of the trajectories, not only the windows), eps_hat,
    counts. ``policy`` (optional): ``policy(feat (B, F), start_action (B, A)) -> (B, A)`` world-model
    actions (e.g. the trained value's fallback, :meth:`SafetyValue.fallback_action`): also
    ``imagined_policy``, the same starts imagined with prior means under that policy's actions --
    the rollouts a value's own fallback makes, which the solver's target reads through V(z')."""
    import jax
    import jax.numpy as jnp

    from unisafe_jax.world_model import get_feat, initial_state

    if context < 1 or horizon < 1:
        raise ValueError(f"exceedance_rates: context and horizon must be >= 1, got {context}, {horizon}")
    eps = uncertainty.epsilon_hat if epsilon is None else epsilon
    if eps is None or not np.isfinite(eps):
        raise ValueError("exceedance_rates: the uncertainty has no finite eps_hat (calibrate it or pass epsilon)")
    length = np.asarray(traj.length)
    sel = np.nonzero(length >= context + 1)[0]
    if max_trajectories is not None:
        sel = sel[:max_trajectories]
    if sel.size == 0:
        raise ValueError(f"exceedance_rates: no trajectory has {context + 1} steps")
    traj = traj.select(sel)
    length = np.asarray(traj.length)
    k_mean, k_samp, k_img, k_img2 = jax.random.split(key, 4)
    enc = world_model.encode(traj, k_mean, sample=False)
    enc_s = world_model.encode(traj, k_samp, sample=True)
    act = np.asarray(traj.action, np.float32)
    n, t_max = act.shape[:2]
    # every posterior transition t -> t + 1 (t < length - 1)
    valid_all = np.arange(t_max - 1)[None] < (length[:, None] - 1)
    u_all = score_in_batches(uncertainty, enc["feat"][:, :-1], act[:, :-1])
    # the windows: transition k = 1..H at time t_k = context + k - 2, valid while t_k + 1 < length
    t_k = context - 1 + np.arange(horizon)
    pad = max(0, int(t_k[-1]) + 2 - t_max)
    a_pad = np.concatenate([act, np.zeros((n, pad, act.shape[-1]), np.float32)], 1) if pad else act
    valid = (t_k[None] + 1) < length[:, None]
    take = lambda x: np.concatenate([x, np.repeat(x[:, -1:], pad, 1)], 1)[:, t_k] if pad else x[:, t_k]
    a_win = a_pad[:, t_k]
    u_post = score_in_batches(uncertainty, take(enc["feat"]), a_win)
    u_post_s = score_in_batches(uncertainty, take(enc_s["feat"]), a_win)
    start = initial_state(world_model.config, (n,)).replace(stoch=jnp.asarray(enc["stoch"][:, context - 1]),
                                                            deter=jnp.asarray(enc["deter"][:, context - 1]))
    out = {}
    for name, sample, k in (("imagined_sample", True, k_img), ("imagined_mean", False, k_img2)):
        img, _ = world_model.imagine(start, k, actions=jnp.asarray(a_win), sample=sample)
        f_img = np.asarray(get_feat(img))                       # f_img[:, j]: after j + 1 transitions
        f_from = np.concatenate([np.asarray(enc["feat"][:, context - 1:context]), f_img[:, :-1]], 1)
        out[name] = _rates(score_in_batches(uncertainty, f_from, a_win) > eps, valid)
    if policy is not None:
        a0 = jnp.asarray(a_win[:, 0])
        img, acts = world_model.imagine(start, k_img2, policy=lambda f, k: policy(f, a0), horizon=horizon, sample=False)
        f_img = np.asarray(get_feat(img))
        f_from = np.concatenate([np.asarray(enc["feat"][:, context - 1:context]), f_img[:, :-1]], 1)
        out["imagined_policy"] = _rates(score_in_batches(uncertainty, f_from, np.asarray(acts)) > eps, valid)
    res = {"epsilon_hat": float(eps), "method": uncertainty.method, "trajectories": int(n),
           "context": int(context), "horizon": int(horizon),
           "posterior_all": _rates(u_all > eps, valid_all) | {"per_step": None},
           "posterior": _rates(u_post > eps, valid), "posterior_sample": _rates(u_post_s > eps, valid), **out}
    return res


def path_values(world_model, uncertainty, traj, *, gamma: float, horizon: int, delta: float, kappa: float = 1.0,
                form: str = "wide", stride: int = 5, context: int = 5) -> dict:
    """The discounted-min value along each observed ID window (no toy model, no critic): windows of up
    to ``horizon`` posterior transitions (every ``stride`` steps from ``context - 1``), margin either
    ``l_z`` alone or ``min(l_z, kappa g((eps - u) / s))`` (``form``), terminal at the window's end ->
    per margin, for windows starting on future-safe and on doomed steps: median value and the share
    above ``delta`` (what the filter would allow if the critic were exact on the data's own actions)."""
    import jax.numpy as jnp

    from unisafe_jax.reachability.api import future_safe_labels
    from unisafe_jax.reachability.bellman import augmented_margin

    eps, scale = float(uncertainty.epsilon_hat), float(getattr(uncertainty, "score_scale", 1.0))
    enc = world_model.encode(traj, sample=False)
    act = np.asarray(traj.action, np.float32)
    safe = future_safe_labels(traj)
    rows = {k: {True: [], False: []} for k in ("l_z", "l_z + OOD")}
    for i in range(traj.num):
        n_steps = int(traj.length[i])
        u = np.asarray(uncertainty.score(jnp.asarray(enc["feat"][i, :max(n_steps - 1, 1)]),
                                         jnp.asarray(act[i, :max(n_steps - 1, 1)])))
        for t0 in range(context - 1, n_steps - 2, stride):
            n = min(horizon, n_steps - 1 - t0)
            lz = enc["margin"][i, t0 + 1:t0 + 1 + n]
            both = np.asarray(augmented_margin(jnp.asarray(lz), jnp.asarray(u[t0:t0 + n]), eps, kappa, None, scale, form))
            for name, m in (("l_z", lz), ("l_z + OOD", both)):
                v = float(m[-1])
                for mk in m[-2::-1]:
                    v = (1 - gamma) * float(mk) + gamma * min(float(mk), v)
                rows[name][bool(safe[i, t0])].append(v)
    out = {"gamma": gamma, "horizon": horizon, "delta": delta, "form": form, "score_scale": scale}
    for name, by in rows.items():
        out[name] = {("future_safe" if k else "doomed"): {
            "windows": len(v), "median": float(np.median(v)) if v else None,
            "share_above_delta": float(np.mean(np.asarray(v) > delta)) if v else None} for k, v in by.items()}
    return out


def implied_values(rates: dict, gamma: float, horizon: int, delta: float, kappa: float = 1.0,
                   m_safe: float = 1.0) -> dict:
    """The toy model's values for measured rates (:func:`exceedance_rates` output) at one gamma:
    per rollout kind, the terminal-horizon value from the per-step rates and the bootstrapped
    value from the overall rate; plus the rates ``delta`` tolerates each way."""
    out = {"gamma": float(gamma), "horizon": int(horizon), "delta": float(delta), "kappa": float(kappa),
           "tolerated_rate_terminal": tolerated_rate(gamma, delta, horizon, m_safe, -kappa),
           "tolerated_rate_bootstrap": tolerated_rate(gamma, delta, None, m_safe, -kappa)}
    for kind in ("posterior", "imagined_sample", "imagined_mean", "imagined_policy"):
        if kind not in rates:
            continue
        r = rates[kind]
        steps = np.asarray([np.nan if x is None else x for x in r["per_step"]], np.float64)[:horizon]
        if steps.size < horizon:
            steps = np.concatenate([steps, np.full(horizon - steps.size, np.nan)])
        # steps no window reaches: the last measured rate carries on
        good = np.isfinite(steps)
        if not good.any():
            continue
        steps = np.where(good, steps, steps[good][-1])
        out[kind] = {"terminal": toy_value(steps, gamma, horizon, m_safe, -kappa),
                     "bootstrap": toy_value(float(r["overall"]), gamma, None, m_safe, -kappa)}
    return out


__all__ = ["toy_value", "tolerated_rate", "exceedance_rates", "implied_values", "path_values"]
