"""When does a signal foresee a failing episode? Per-step AUROC of doomed vs future-safe trajectories.

A safety filter can only prevent a failure it sees coming, and only once the failure has become
foreseeable at all. These functions measure, at each step ``t`` of held-out trajectories, how well a
signal ranks the trajectories that will fail (*doomed*) above those that will not (*future-safe*),
among the trajectories still running and not yet failed at ``t``:

* a **probe**: features ``(n, F)`` at step ``t`` (the privileged state, the proprioception, the
  posterior latent, ...) -> a ridge-regression direction fitted on other trajectories (labels +-1),
  scored on the held-out ones: "is the information there, linearly?";
* a **score**: a number ``(n,)`` per trajectory at step ``t``, larger = more doomed (minus the failure
  head's margin, minus the minimum margin an imagined rollout reaches, minus a critic's Q): "does the
  model's own read-out use it?".

An AUROC of 0.5 is chance, 1 a perfect ranking, and below 0.5 an *inverted* one (the signal calls the
future-safe trajectories the more dangerous). Trajectory layout: :class:`unisafe_jax.data.trajectories.Trajectories`
(labels ``< 0`` on failure steps).
"""

from __future__ import annotations

from typing import Callable, Mapping

import numpy as np

from unisafe_jax.metrics import auroc, ridge_fit

Features = Callable[[object, np.ndarray, int], np.ndarray]   # (traj, indices (n,), t) -> (n, F)
Score = Callable[[object, np.ndarray, int], np.ndarray]      # (traj, indices (n,), t) -> (n,), larger = doomed


def doomed_and_first_failure(traj) -> tuple[np.ndarray, np.ndarray]:
    """(doomed (N,) bool: any valid step labelled failure, first failure step (N,) int, -1 where none)."""
    bad = (np.asarray(traj.label) < 0) & traj.valid_mask()
    doomed = bad.any(1)
    return doomed, np.where(doomed, bad.argmax(1), -1)


def alive_at(traj, first_failure: np.ndarray, t: int) -> np.ndarray:
    """Indices of the trajectories with a transition out of step ``t`` (length > t + 1) and no failure
    at or before ``t``: those a filter acting at ``t`` could still save."""
    length = np.asarray(traj.length)
    return np.nonzero((length > t + 1) & ((first_failure < 0) | (first_failure > t)))[0]


def ranking_auroc(score, doomed) -> float:
    """AUROC of ``score`` (n,) for doomed (n,) bool above future-safe; NaN when one class is empty."""
    score, doomed = np.asarray(score, np.float64), np.asarray(doomed, bool)
    if doomed.all() or not doomed.any():
        return float("nan")
    return auroc(score[~doomed], score[doomed])


def ridge_direction(x: np.ndarray, doomed: np.ndarray, ridge: float = 1e-2) -> Callable[[np.ndarray], np.ndarray]:
    """Fit a ridge regression of +-1 doom labels on standardised features ``x`` (n, F) (bias unpenalised,
    penalty ``ridge * n``); returns the scoring function (m, F) -> (m,)."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[0] != np.asarray(doomed).shape[0]:
        raise ValueError(f"ridge_direction: features must be (n, F) with n = {np.asarray(doomed).shape[0]} labels, "
                         f"got {x.shape}")
    return ridge_fit(x, 2.0 * np.asarray(doomed, np.float64) - 1.0, ridge)


def foresight_curve(steps, fit_traj, score_traj, probes: Mapping[str, Features] | None = None,
                    scores: Mapping[str, Score] | None = None, ridge: float = 1e-2, min_fit: int = 6) -> list[dict]:
    """One row per step ``t`` in ``steps``: ``t``, ``fit`` / ``scored`` trajectory counts, ``doomed_share``
    of the scored ones, and ``auroc`` {name: AUROC} for every probe (fitted on ``fit_traj``'s trajectories
    alive at ``t``, scored on ``score_traj``'s) and every score (on ``score_traj``'s alone). Steps where
    fewer than ``min_fit`` fitting trajectories are alive, or the scored ones are all of one class, are
    left out."""
    probes, scores = dict(probes or {}), dict(scores or {})
    d_fit, f_fit = doomed_and_first_failure(fit_traj)
    d_sc, f_sc = doomed_and_first_failure(score_traj)
    rows = []
    for t in steps:
        t = int(t)
        i_fit, i_sc = alive_at(fit_traj, f_fit, t), alive_at(score_traj, f_sc, t)
        y_fit, y_sc = d_fit[i_fit], d_sc[i_sc]
        if len(i_fit) < min_fit or y_sc.all() or not y_sc.any():
            continue
        res = {}
        for name, feat in probes.items():
            if y_fit.all() or not y_fit.any():
                res[name] = float("nan")
                continue
            direction = ridge_direction(feat(fit_traj, i_fit, t), y_fit, ridge)
            res[name] = ranking_auroc(direction(feat(score_traj, i_sc, t)), y_sc)
        for name, fn in scores.items():
            res[name] = ranking_auroc(fn(score_traj, i_sc, t), y_sc)
        rows.append({"t": t, "fit": int(len(i_fit)), "scored": int(len(i_sc)), "doomed_share": float(y_sc.mean()),
                     "auroc": res})
    return rows


def intervention_lead(q, delta: float, traj) -> dict:
    """When would a least-restrictive filter ``allow = q > delta`` first intervene?

    ``q`` (N, T): a value of each step's own action (the task policy's, here the data's), e.g.
    Q(z_t, a_t). On a doomed trajectory the first step t < first failure with q <= delta is the
    intervention and ``first failure - t`` its *lead* (steps the fallback has to save the episode); on
    a future-safe one any valid step with q <= delta (up to the last transition) is a false alarm.
    Returns ``doomed`` / ``future_safe`` counts, ``caught`` (share of doomed trajectories with an
    intervention before the failure), ``lead_median`` (steps, NaN if none caught), ``leads`` (list),
    ``false_alarm`` (share of future-safe trajectories with an intervention) and
    ``false_alarm_step_median`` (step of the first one)."""
    q = np.asarray(q, np.float64)
    doomed, first = doomed_and_first_failure(traj)
    length = np.asarray(traj.length)
    if q.shape != np.asarray(traj.label).shape:
        raise ValueError(f"intervention_lead: q must have the labels' shape {np.asarray(traj.label).shape}, got {q.shape}")
    leads, alarms, alarm_steps = [], [], []
    for i in range(q.shape[0]):
        end = first[i] if doomed[i] else max(int(length[i]) - 1, 0)
        hits = np.nonzero(~(q[i, :end] > delta))[0]
        if doomed[i]:
            if hits.size:
                leads.append(int(first[i] - hits[0]))
        else:
            alarms.append(bool(hits.size))
            if hits.size:
                alarm_steps.append(int(hits[0]))
    nd, ns = int(doomed.sum()), int((~doomed).sum())
    return {"doomed": nd, "future_safe": ns, "caught": len(leads) / nd if nd else float("nan"),
            "lead_median": float(np.median(leads)) if leads else float("nan"), "leads": leads,
            "false_alarm": float(np.mean(alarms)) if alarms else float("nan"),
            "false_alarm_step_median": float(np.median(alarm_steps)) if alarm_steps else float("nan")}


__all__ = ["doomed_and_first_failure", "alive_at", "ranking_auroc", "ridge_direction", "foresight_curve",
           "intervention_lead"]
