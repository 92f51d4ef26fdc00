"""Ensemble training pairs from the world model's own imagination (opt-in; not in the paper).

The paper trains the ensemble on posterior transitions ``(feat_t, a_t) -> deter_{t+1}`` only, but
the reachability solver queries it on *imagined* (prior) latents, which drift off the posterior
ones (quick Dubins OOD-only model, ``experiments.imagination_drift``: 1% of held-out ID posterior
transitions score above eps_hat, 44% after 23 open-loop imagined steps with their own actions). This module builds
extra pairs on that drift: from posterior starts of the training split, imagine ``horizon`` steps
with the dataset's actions (so the actions stay in distribution) and pair each imagined latent and
the next dataset action with the imagined next ``deter``. The targets are exact: ``deter`` is the
GRU's deterministic function of (stoch, deter, action).

    imagined_pairs(wm_params, wm_config, feat (N, T, F), action (N, T, A), length (N,), horizon,
                   max_starts, key) -> inputs (M, F + A), targets (M, D),  M = starts * (horizon - 1)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.world_model import get_feat, imagine, initial_state, stoch_dim


def _starts(length: np.ndarray, horizon: int) -> np.ndarray:
    """(M, 2) (trajectory, t) with actions a_t .. a_{t+horizon-1} all inside the trajectory."""
    t_max = int(np.max(length))
    i, t = np.nonzero(np.arange(t_max)[None, :] + horizon <= (length[:, None] - 1))
    return np.stack([i, t], -1)


def imagined_pairs(wm_params, wm_config, feat, action, length, horizon: int, max_starts: int, key,
                   chunk: int = 4096, sample: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """See the module docstring. ``sample``: sample the imagined stochastic state (as the
    reachability imagination does)."""
    feat, action, length = np.asarray(feat, np.float32), np.asarray(action, np.float32), np.asarray(length)
    if horizon < 2:
        raise ValueError(f"horizon must be >= 2 (one imagined step gives no new pair), got {horizon}")
    if max_starts < 1:
        raise ValueError(f"max_starts must be >= 1, got {max_starts}")
    if action.shape[:2] != feat.shape[:2] or length.shape != feat.shape[:1]:
        raise ValueError(f"feat {feat.shape}, action {action.shape} and length {length.shape} disagree on (N, T)")
    s = stoch_dim(wm_config)
    if feat.shape[-1] != s + wm_config.deter:
        raise ValueError(f"feat must be [stoch, deter] of size {s + wm_config.deter}, got {feat.shape[-1]}")
    starts = _starts(length, horizon)
    if len(starts) == 0:
        raise ValueError(f"no trajectory is longer than horizon + 1 = {horizon + 1} steps")
    k_sel, k_img = jax.random.split(key)
    if len(starts) > max_starts:
        pick = np.asarray(jax.random.choice(k_sel, len(starts), (max_starts,), replace=False))
        starts = starts[np.sort(pick)]
    steps = np.arange(horizon)

    @jax.jit
    def run(f0, acts, k):
        state = initial_state(wm_config, f0.shape[:1]).replace(stoch=f0[:, :s], deter=f0[:, s:])
        states, _ = imagine(wm_params, wm_config, state, k, actions=acts, sample=sample)
        return get_feat(states), states.deter

    chunk = min(chunk, len(starts))
    ins, outs = [], []
    for c in range(0, len(starts), chunk):
        n = min(chunk, len(starts) - c)
        rows = np.arange(c, c + chunk) % len(starts)      # the last chunk padded by wrapping: one compile
        i, t = starts[rows, 0], starts[rows, 1]
        acts = action[i[:, None], t[:, None] + steps[None, :]]            # (B, H, A): a_t .. a_{t+H-1}
        f, d = run(jnp.asarray(feat[i, t]), jnp.asarray(acts), jax.random.fold_in(k_img, c))
        f, d, acts = np.asarray(f)[:n], np.asarray(d)[:n], acts[:n]       # state h = prior after a_{t+h}
        ins.append(np.concatenate([f[:, :-1], acts[:, 1:]], -1).reshape(-1, f.shape[-1] + acts.shape[-1]))
        outs.append(d[:, 1:].reshape(-1, d.shape[-1]))
    return np.concatenate(ins), np.concatenate(outs)


__all__ = ["imagined_pairs"]
