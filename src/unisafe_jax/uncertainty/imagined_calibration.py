"""A threshold for the value: the conformal quantile of u on imagined ID rollouts (opt-in; not in the paper).

The paper calibrates ``epsilon_hat`` on posterior transitions of held-out ID trajectories, and the
runtime filter queries u on posterior latents -- the guarantee holds there. The reachability solver,
though, scores u on *imagined* latents (prior means, ``latent_kind``), and where the world model's
imagination drifts off the posterior manifold, ID rollouts cross ``epsilon_hat`` far more often than
``alpha_trans`` (issue 30's exceedance rates: 35-51 % of imagined ID steps on the quick Dubins model
trained on 1050 trajectories, against the 2.9 % its value tolerates). This module calibrates a
second threshold on exactly what the value sees: the calibration trajectories imagined open loop
with their own actions from posterior-mean starts, every ``stride`` steps from ``context``, for
``horizon`` transitions (those inside the trajectory), put through the same trajectory-level
conformal quantile (:func:`unisafe_jax.uncertainty.conformal.calibrate_threshold`), each imagined
window one "trajectory". The runtime filter keeps the posterior ``epsilon_hat``.

    imagined_window_scores(world_model, uncertainty, traj, *, context, horizon, stride)
        -> scores (M, horizon), lengths (M,)
    calibrate_on_imagination(world_model, uncertainty, traj, alpha_trans, alpha_cal, ...)
        -> (epsilon, report)

Measured (RESULTS.md, issue 30): on the 1050-trajectory quick obstacle model this threshold removes
UNISafe's over-conservatism (recall 0.58 -> 0.98) and with it the FPR gain over LatentSafe.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from unisafe_jax.uncertainty.interface import score_in_batches


def imagined_window_scores(world_model, uncertainty, traj, *, context: int = 5, horizon: int = 20,
                           stride: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """u along open-loop imagined windows of ``traj`` (module docstring).

    A window starts at every step ``t0 = context, context + stride, ...`` of each trajectory: the
    posterior mean after observing steps ``0 .. t0 - 1`` is imagined forward (prior means) under the
    trajectory's actions ``a_{t0-1} .. a_{t0+horizon-2}``; transition ``k`` of the window is scored as
    ``u(z_k, a_{t0-1+k})`` with ``z_0`` the posterior start, and counts while ``t0 + k < length``.
    Returns the scores (M, horizon) of the M windows with at least one such transition (NaN past
    their end) and their lengths (M,)."""
    import jax
    import jax.numpy as jnp

    from unisafe_jax.world_model import get_feat, initial_state

    if context < 1 or horizon < 1 or stride < 1:
        raise ValueError(f"context, horizon and stride must be >= 1, got {context}, {horizon}, {stride}")
    length = np.asarray(traj.length)
    if int(length.max()) <= context:
        raise ValueError(f"no trajectory has more than context = {context} steps (longest {int(length.max())})")
    enc = world_model.encode(traj, jax.random.PRNGKey(0), sample=False)
    act = np.asarray(traj.action, np.float32)
    n = act.shape[0]
    act = np.concatenate([act, np.zeros((n, horizon + 1, act.shape[-1]), np.float32)], 1)
    feat, stoch, deter = (np.asarray(enc[k]) for k in ("feat", "stoch", "deter"))
    scores, lengths = [], []
    for t0 in range(context, int(length.max()), stride):
        n_valid = np.clip(length - t0, 0, horizon)
        keep = n_valid >= 1
        if not keep.any():
            continue
        a_win = act[:, t0 - 1:t0 - 1 + horizon]
        start = initial_state(world_model.config, (n,)).replace(stoch=jnp.asarray(stoch[:, t0 - 1]),
                                                                deter=jnp.asarray(deter[:, t0 - 1]))
        img, _ = world_model.imagine(start, actions=jnp.asarray(a_win), sample=False)
        f_from = np.concatenate([feat[:, t0 - 1:t0], np.asarray(get_feat(img))[:, :-1]], 1)
        u = score_in_batches(uncertainty, f_from, a_win)
        u = np.where(np.arange(horizon)[None] < n_valid[:, None], u, np.nan)
        scores.append(u[keep])
        lengths.append(n_valid[keep])
    return np.concatenate(scores).astype(np.float32), np.concatenate(lengths).astype(np.int64)


def calibrate_on_imagination(world_model, uncertainty, traj, alpha_trans: float, alpha_cal: float, *,
                             context: int = 5, horizon: int = 20, stride: int = 10) -> tuple[float, dict[str, Any]]:
    """(epsilon, report): the conformal threshold of :func:`imagined_window_scores` -- at most
    ``alpha_trans`` of an exchangeable imagined ID window's transitions above it, with probability
    ``>= 1 - alpha_cal`` over windows. ``report`` is ``calibrate_threshold``'s plus the window
    settings and the posterior ``epsilon_hat`` beside it."""
    from unisafe_jax.uncertainty.conformal import calibrate_threshold

    scores, lengths = imagined_window_scores(world_model, uncertainty, traj, context=context, horizon=horizon,
                                             stride=stride)
    eps, report = calibrate_threshold(scores, lengths, alpha_trans, alpha_cal)
    report = {**report, "windows": int(len(lengths)), "context": int(context), "horizon": int(horizon),
              "stride": int(stride), "latent": "imagined, prior means",
              "posterior_epsilon_hat": None if uncertainty.epsilon_hat is None else float(uncertainty.epsilon_hat)}
    return float(eps), report
