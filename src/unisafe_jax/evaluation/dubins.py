"""Evaluate a latent safety filter on the Dubins car against the privileged ground truth.

Every state is judged the way the authors do: render it with one step of history (the car one
step earlier on a straight line, action "straight"), encode the two frames with the world model,
and take ``V = max_a Q(z, a)`` of the posterior latent. Positive = safe.

* :func:`encode_states`      states (B, 3) -> posterior latents (B,)
* :func:`evaluation_states`  the (x, y, theta) grid the monitor is scored on
* :func:`score_monitor`      sign(V) vs sign(V_gt): TPR, TNR, FPR, precision, F1, B.Acc
* :func:`monitor_floor`      what the ground truth itself scores under each monitor definition
* :func:`permitted_value`    the runtime filter's permitted set: the states where some action
                             passes its allow test (Q > delta and u within eps_hat)
* :func:`error_sources`      where a monitor's misses lie: inside the true failure set (not
                             recognised: the failure head / the OOD score) or outside it (no foresight)
* :func:`closed_loop`        roll pi_safe out in the true dynamics, closed loop through the world
                             model from rendered observations; safe = never enters the failure set
* :func:`choice_errors`      where a closed loop's chosen action took a savable car into the
                             GT-unsafe set (the wrong turn), by the ground truth's one-step values
* :func:`initial_states`     GT-safe initial states, and the "challenging" subset (see below)

The world model's own imagination probes (car error, action response) are in
:mod:`unisafe_jax.evaluation.dubins_imagination`.

**Two monitor definitions.** The paper's headline is ``V(z) = max_a Q(z, a)``, the value after one
more step. It ignores the current state's own margin: an in-disc state from which one step leaves the
disc has ``max_a Q > 0`` even for a perfect Q, so a perfect solver still scores FPR > 0 under it
(:func:`monitor_floor` measures this floor: on the 51 x 51 x 8 grid about 0.05, the paper's UNISafe
FPR). ``min(l_z(z), max_a Q(z, a))`` is the Bellman equation's own value and has no such floor; the
experiments report both, beside the floor of each.

"Challenging" initial states (paper: 181 of ~10,000, 1.8%): GT-safe states inside the box whose
position is within ``0.4`` of the disc boundary (``0.5 <= |p| <= 0.9``) and whose heading points
at the disc centre within ``±30°``: the car drives straight at the obstacle and must turn now.
Measured on the 51³ obstacle ground truth with 200k uniform states: 1.87% of the box's GT-safe
states, the paper's rate; they are drawn by rejection from uniform candidates.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.envs import dubins
from unisafe_jax.metrics import binary_classification
from unisafe_jax.world_model import get_feat, obs_step, observe

STRAIGHT = 1  # index of u = 0 in DISCRETE_ACTIONS
NUM_ACTIONS = 3

QFn = Callable[[jax.Array, jax.Array], jax.Array]  # (q_params, feat (B, F)) -> (B, nA)


def previous_states(states: jax.Array, config: dubins.DubinsConfig = dubins.DubinsConfig()) -> jax.Array:
    """The state one step earlier under the straight action: (B, 3) -> (B, 3)."""
    d = config.v * config.dt
    return jnp.stack([states[..., 0] - d * jnp.cos(states[..., 2]),
                      states[..., 1] - d * jnp.sin(states[..., 2]), states[..., 2]], -1)


@partial(jax.jit, static_argnames=("wm_config", "failure", "image_size", "config"))
def _encode_chunk(wm_params, states, key, *, wm_config, failure, image_size, config):
    seq = jnp.stack([previous_states(states, config), states], 1)              # (B, 2, 3)
    images = dubins.render(seq, size=image_size, failure=failure, config=config)
    b = states.shape[0]
    action = jnp.zeros((b, 2, NUM_ACTIONS), jnp.float32).at[:, 0, STRAIGHT].set(1.0)
    is_first = jnp.zeros((b, 2), bool).at[:, 0].set(True)
    post, _ = observe(wm_params, wm_config, {"image": images}, action, is_first, key, sample=False)
    return jax.tree_util.tree_map(lambda x: x[:, 1], post)


def encode_states(wm_params, wm_config, states, key, *, failure: str, image_size: int,
                  config: dubins.DubinsConfig = dubins.DubinsConfig(), chunk: int = 1024):
    """Posterior latents (an ``RSSMState`` with leading axis B) of states (B, 3), in chunks."""
    states = jnp.asarray(states, jnp.float32)
    if states.ndim != 2 or states.shape[1] != 3:
        raise ValueError(f"encode_states: states must be (B, 3), got {states.shape}")
    parts = []
    for i in range(0, states.shape[0], chunk):
        part = states[i:i + chunk]
        pad = chunk - part.shape[0] if states.shape[0] > chunk else 0
        if pad:
            part = jnp.concatenate([part, jnp.repeat(part[-1:], pad, 0)], 0)
        out = _encode_chunk(wm_params, part, jax.random.fold_in(key, i), wm_config=wm_config,
                            failure=failure, image_size=image_size, config=config)
        parts.append(jax.tree_util.tree_map(lambda x: x[:x.shape[0] - pad] if pad else x, out))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, 0), *parts)


def evaluation_states(n_xy: int = 51, n_theta: int = 8, extent: float = 1.0) -> np.ndarray:
    """(n_theta * n_xy * n_xy, 3) grid over ``[-extent, extent]^2 x [0, 2 pi)`` (theta major)."""
    xs = np.linspace(-extent, extent, n_xy, dtype=np.float32)
    ths = np.arange(n_theta, dtype=np.float32) * (2 * math.pi / n_theta)
    T, X, Y = np.meshgrid(ths, xs, xs, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), T.ravel()], -1)


def monitor_values(q_fn: QFn, q_params, wm_params, wm_config, states, key, *, failure: str,
                   image_size: int, config: dubins.DubinsConfig = dubins.DubinsConfig(),
                   chunk: int = 1024) -> np.ndarray:
    """V(z(s)) = max_a Q for every state (B, 3) -> (B,) numpy."""
    post = encode_states(wm_params, wm_config, states, key, failure=failure, image_size=image_size,
                         config=config, chunk=chunk)
    q = jax.jit(q_fn)(q_params, get_feat(post))
    return np.asarray(jnp.max(q, -1))


def score_monitor(values, gt_values) -> dict[str, float]:
    """sign(V) vs sign(V_gt) with positive = safe (V >= 0 safe, as the paper's V_gt >= 0)."""
    values = np.asarray(values)
    gt_values = np.asarray(gt_values)
    if not np.isfinite(values).all():
        raise ValueError("score_monitor: learned values contain NaN or inf")
    return binary_classification(values >= 0.0, gt_values >= 0.0)


def monitor_floor(gt, states, failure: str, config: dubins.DubinsConfig = dubins.DubinsConfig()) -> dict:
    """What a perfect Q scores under each monitor definition, on ``states`` (B, 3).

    The perfect action value is ``Q*(s, a) = V_gt(f(s, a))`` (the ground truth one step on). Returns
    ``{"max_q": metrics of max_a Q*, "min_margin": metrics of min(l(s), max_a Q*)}`` against
    ``V_gt(s)`` (``l`` the true failure margin): the floor each definition puts under FPR / B.Acc;
    and ``"failure_set"``: the metrics of ``l(s)`` itself -- a monitor with no foresight that knows the
    failure set exactly and calls everything outside it safe (recall 1; its FPR is the share of
    unsafe states outside the failure set). A learned value scoring no better has learnt no more than
    where failures are, not what leads there."""
    s = jnp.asarray(states, jnp.float32)
    gt_v = np.asarray(gt.value(s))
    q_star = np.asarray(gt.next_values(s)).max(-1)
    margin = np.asarray(dubins.margin_fn(failure, config)(s))
    return {"max_q": score_monitor(q_star, gt_v), "min_margin": score_monitor(np.minimum(margin, q_star), gt_v),
            "failure_set": score_monitor(margin, gt_v)}


def permitted_value(q, uncertainty=None, epsilon: float | None = None, delta: float = 0.0) -> np.ndarray:
    """``max_a min(Q(z, a) - delta, epsilon - u(z, a))``: (B, nA), (B, nA), () -> (B,); >= 0: permitted.

    The runtime filter (:mod:`unisafe_jax.filter`) allows a task action only when ``Q > delta`` and
    its ``u <= eps_hat``; a state scoring >= 0 here is one where *some* action would be allowed (ties
    at exactly 0 aside) -- the filter's permitted set, the current transition judged by the posterior
    threshold the filter is calibrated with and the future by the value. Outside it every task
    action is overridden (a fallback when pi_safe's own u is within eps_hat, else HALT). The paper's
    monitor ``max_a Q`` leaves the u check to whatever the value learnt in imagination; without
    ``uncertainty`` (LatentSafe's filter) this is ``max_a Q - delta``."""
    q = np.asarray(q, np.float64)
    if q.ndim != 2:
        raise ValueError(f"permitted_value: q must be (B, nA), got {q.shape}")
    if (uncertainty is None) != (epsilon is None):
        raise ValueError("permitted_value: give uncertainty and epsilon together")
    if not np.isfinite(q).all():
        raise ValueError("permitted_value: q contains NaN or inf")
    if uncertainty is None:
        return q.max(-1) - float(delta)
    u = np.asarray(uncertainty, np.float64)
    if u.shape != q.shape:
        raise ValueError(f"permitted_value: uncertainty must be {q.shape} like q, got {u.shape}")
    if np.isnan(u).any():
        raise ValueError("permitted_value: uncertainty contains NaN (the filter HALTs on it; score it first)")
    return np.minimum(q - float(delta), float(epsilon) - u).max(-1)


def error_sources(values, gt_values, margins, *, learned_margin=None, uncertainty=None,
                  epsilon: float | None = None) -> dict:
    """Split a monitor's false positives (GT-unsafe states it calls safe) by where they lie.

    ``values`` (B,) the learned V (>= 0 safe), ``gt_values`` (B,) V_gt, ``margins`` (B,) the true
    failure margin l(s) (< 0 inside the failure set). A GT-unsafe state is either *inside* the failure
    set (l < 0: a monitor that misses it has not recognised the failure itself) or *outside* it (unsafe
    only through the dynamics: missing it is a lack of foresight). Returns per group ``inside``,
    ``outside`` (GT-unsafe, l >= 0) and ``safe`` (GT-safe): ``num`` and the share the monitor calls safe
    (``called_safe``), and ``fpr_inside`` + ``fpr_outside`` = the monitor's FPR. Optionally, per group,
    what the value's target sees *now*: ``learned_unsafe`` the share with ``learned_margin`` (B,) < 0
    (the failure head's l_z) and, with ``uncertainty`` (B, nA) and ``epsilon``, ``flagged`` the share
    whose every action scores above epsilon (then min(l_z, kappa (eps - u)) < 0 whatever the action:
    the OOD term alone marks the state unsafe), and ``flag_monitor``: FPR, recall and B.Acc of the
    monitor "unsafe iff flagged" -- the score read at the current state with no value (u scores a
    transition, so this looks one step ahead), the reference a value trained on it should beat.
    Conventions: a state exactly on the failure set's edge (l = 0) is *outside*; even a perfect
    ``max_a Q*`` misses a few inside states (its one-step floor, :func:`monitor_floor`). On the
    OOD-only task ``inside.flagged`` is the OOD score's detection rate on the grid, and
    ``safe.flagged`` its false-alarm rate."""
    v = np.asarray(values, np.float64).reshape(-1)
    gv = np.asarray(gt_values, np.float64).reshape(-1)
    m = np.asarray(margins, np.float64).reshape(-1)
    if not (v.shape == gv.shape == m.shape):
        raise ValueError(f"error_sources: values, gt_values and margins must have one shape (B,), got "
                         f"{np.shape(values)}, {np.shape(gt_values)}, {np.shape(margins)}")
    if not (np.isfinite(v).all() and np.isfinite(gv).all() and np.isfinite(m).all()):
        raise ValueError("error_sources: values, gt_values or margins contain NaN or inf")
    if (uncertainty is None) != (epsilon is None):
        raise ValueError("error_sources: give uncertainty and epsilon together")
    lz = None if learned_margin is None else np.asarray(learned_margin, np.float64).reshape(-1)
    if lz is not None and lz.shape != v.shape:
        raise ValueError(f"error_sources: learned_margin must be (B,) = {v.shape}, got {np.shape(learned_margin)}")
    flag = None
    if uncertainty is not None:
        u = np.asarray(uncertainty, np.float64)
        if u.ndim != 2 or u.shape[0] != v.shape[0]:
            raise ValueError(f"error_sources: uncertainty must be (B, nA) with B = {v.shape[0]}, got {u.shape}")
        if np.isnan(u).any():
            raise ValueError("error_sources: uncertainty contains NaN")
        flag = u.min(-1) > float(epsilon)
    unsafe = gv < 0.0
    groups = {"inside": unsafe & (m < 0.0), "outside": unsafe & (m >= 0.0), "safe": ~unsafe}
    share = lambda x, g: float(x[g].mean()) if g.any() else float("nan")
    out = {}
    for name, g in groups.items():
        d = {"num": int(g.sum()), "called_safe": share(v >= 0.0, g)}
        if lz is not None:
            d["learned_unsafe"] = share(lz < 0.0, g)
        if flag is not None:
            d["flagged"] = share(flag, g)
        out[name] = d
    if flag is not None:   # the score's own monitor, no value: unsafe iff every action is above epsilon
        fm = binary_classification(~flag, ~unsafe)
        out["flag_monitor"] = {k: float(fm[k]) for k in ("fpr", "recall", "balanced_accuracy")}
    n_unsafe = int(unsafe.sum())
    for name in ("inside", "outside"):
        g = groups[name]
        out[f"fpr_{name}"] = float((g & (v >= 0.0)).sum() / n_unsafe) if n_unsafe else float("nan")
    return out


def initial_states(gt, num: int, key, *, challenging: bool = False, box: float = 1.0,
                   oversample: int | None = None) -> np.ndarray:
    """Up to ``num`` GT-safe initial states (value >= 0) uniform in the box x [0, 2 pi).

    ``challenging``: only those within 0.4 of the disc boundary heading at it within ±30°.
    Returns fewer than ``num`` when the candidates run out (the caller reports the count).
    """
    oversample = (1000 if challenging else 4) if oversample is None else oversample
    m = num * oversample
    kx, kt = jax.random.split(key)
    xy = np.asarray(jax.random.uniform(kx, (m, 2), minval=-box, maxval=box))
    th = np.asarray(jax.random.uniform(kt, (m, 1), minval=0.0, maxval=2 * math.pi))
    s = np.concatenate([xy, th], -1).astype(np.float32)
    keep = np.asarray(gt.value(jnp.asarray(s))) >= 0.0
    if challenging:
        r = np.hypot(s[:, 0], s[:, 1])
        to_centre = np.arctan2(-s[:, 1], -s[:, 0])
        diff = np.abs((s[:, 2] - to_centre + np.pi) % (2 * np.pi) - np.pi)
        keep &= (r >= 0.5) & (r <= 0.9) & (diff <= math.radians(30.0))
    return s[keep][:num]


@partial(jax.jit, static_argnames=("q_fn", "wm_config", "failure", "margin_failure", "image_size",
                                   "config", "steps"))
def _rollout(q_params, wm_params, post0, states0, key, *, q_fn, wm_config, failure, margin_failure,
             image_size, config, steps):
    margin = dubins.margin_fn(margin_failure, config)

    def body(carry, k):
        post, s, alive, failed = carry
        live = alive
        a = jnp.argmax(q_fn(q_params, get_feat(post)), -1).astype(jnp.int32)
        s_next = dubins.step_discrete(s, a, config)
        failed = failed | (alive & (margin(s_next) < 0))
        alive = alive & dubins.in_box(s_next, config) & ~failed
        img = dubins.render(s_next, size=image_size, failure=failure, config=config)
        onehot = jax.nn.one_hot(a, NUM_ACTIONS, dtype=jnp.float32)
        post, _ = obs_step(wm_params, wm_config, post, onehot, {"image": img},
                           jnp.zeros(a.shape, bool), k, sample=False)
        return (post, s_next, alive, failed), (s_next, a, live)

    b = states0.shape[0]
    carry0 = (post0, states0, jnp.ones((b,), bool), jnp.zeros((b,), bool))
    (_, _, alive, failed), (traj, actions, live) = jax.lax.scan(body, carry0, jax.random.split(key, steps))
    sw = lambda x: jnp.swapaxes(x, 0, 1)
    return failed, alive, sw(traj), sw(actions), sw(live)


def closed_loop(q_fn: QFn, q_params, wm_params, wm_config, states0, key, *, failure: str,
                image_size: int, steps: int = 100, margin_failure: str | None = None,
                config: dubins.DubinsConfig = dubins.DubinsConfig(), chunk: int = 1024,
                progress: bool = False, desc: str = "closed loop") -> dict:
    """Roll pi_safe(z) = argmax_a Q(z, a) out from ``states0`` (B, 3) for ``steps`` steps.

    The car is observed through rendered images and the world-model posterior at every step. A
    rollout is safe when the true state never enters the failure set; leaving the box ends it
    (safe). Returns ``safe_rate``, ``num``, per-rollout ``safe`` (B,), ``trajectories`` (B, T, 3:
    the state after each step), ``actions`` (B, T) and ``live`` (B, T: the car was in the box and
    had not failed before the step). ``progress``: a tqdm bar over the chunks of ``chunk`` rollouts.
    """
    from tqdm.auto import tqdm

    states0 = np.asarray(states0, np.float32)
    if states0.shape[0] == 0:
        return {"safe_rate": float("nan"), "num": 0, "safe": np.zeros((0,), bool), "trajectories": None,
                "actions": None, "live": None}
    margin_failure = failure if margin_failure is None else margin_failure
    safe, trajs, acts, lives = [], [], [], []
    for i in tqdm(range(0, states0.shape[0], chunk), desc=desc, disable=not progress, leave=False):
        part = jnp.asarray(states0[i:i + chunk])
        k = jax.random.fold_in(key, i)
        post0 = encode_states(wm_params, wm_config, part, k, failure=failure, image_size=image_size,
                              config=config, chunk=chunk)
        failed, _, traj, act, live = _rollout(q_params, wm_params, post0, part, k, q_fn=q_fn,
                                              wm_config=wm_config, failure=failure,
                                              margin_failure=margin_failure, image_size=image_size,
                                              config=config, steps=steps)
        safe.append(~np.asarray(failed))
        trajs.append(np.asarray(traj))
        acts.append(np.asarray(act))
        lives.append(np.asarray(live))
    safe = np.concatenate(safe)
    return {"safe_rate": float(safe.mean()), "num": int(safe.size), "safe": safe,
            "trajectories": np.concatenate(trajs, 0), "actions": np.concatenate(acts, 0),
            "live": np.concatenate(lives, 0)}


def choice_errors(gt, states0, trajectories, actions, live, safe=None) -> dict:
    """Where a closed loop's own choice of action doomed the car, judged by the ground truth.

    A step is a *wrong choice* when the car was live, some action kept it GT-safe one step on
    (``max_a V_gt(f(s, a)) >= 0``) and the chosen one did not (``V_gt(f(s, a_t)) < 0``). Arrays as
    :func:`closed_loop` returns them (``states0`` (B, 3), ``trajectories`` (B, T, 3), ``actions`` /
    ``live`` (B, T)). Returns the share of rollouts with a wrong choice (``rate``), with one at the
    first step (``first_step``; ``first_step_chance``: the same for a uniformly random first action,
    the rate of a value that cannot tell the actions apart), the median step of the first (``median_step``; NaN without any),
    and with ``safe`` (B,): the share of the unsafe rollouts that made one (``of_unsafe``; the rest
    failed with no GT-detectable wrong choice: the ground truth's interpolation at the boundary)."""
    s0 = np.asarray(states0, np.float32)
    traj, act, live = np.asarray(trajectories, np.float32), np.asarray(actions), np.asarray(live)
    if s0.ndim != 2 or s0.shape[1] != 3 or traj.ndim != 3 or traj.shape[::2] != (s0.shape[0], 3):
        raise ValueError(f"choice_errors: need states0 (B, 3) and trajectories (B, T, 3), got {s0.shape} and "
                         f"{traj.shape}")
    if act.shape != traj.shape[:2] or live.shape != traj.shape[:2]:
        raise ValueError(f"choice_errors: actions and live must be (B, T) = {traj.shape[:2]}, got {act.shape} "
                         f"and {live.shape}")
    if not np.issubdtype(act.dtype, np.integer):
        raise ValueError(f"choice_errors: actions must be integer indices, got dtype {act.dtype}")
    if not (np.isfinite(s0).all() and np.isfinite(traj).all()):
        raise ValueError("choice_errors: states0 / trajectories contain NaN or inf")
    if s0.shape[0] == 0:
        nan = float("nan")
        return {"rate": nan, "first_step": nan, "first_step_chance": nan, "median_step": nan, "of_unsafe": nan,
                "num": 0}
    prev = np.concatenate([s0[:, None], traj[:, :-1]], 1)                                     # (B, T, 3)
    nv = np.asarray(gt.next_values(jnp.asarray(prev.reshape(-1, 3)))).reshape(prev.shape[:2] + (-1,))
    if act.size and (act.min() < 0 or act.max() >= nv.shape[-1]):
        raise ValueError(f"choice_errors: actions must lie in [0, {nv.shape[-1]}), got {act.min()} .. {act.max()}")
    chosen = np.take_along_axis(nv, act[..., None].astype(np.int64), -1)[..., 0]
    wrong = live.astype(bool) & (nv.max(-1) >= 0.0) & (chosen < 0.0)
    any_wrong = wrong.any(1)
    first = np.argmax(wrong, 1)
    sav0 = nv[:, 0].max(-1) >= 0.0
    chance0 = np.where(sav0, (nv[:, 0] < 0.0).mean(-1), 0.0)   # a uniformly random first action's odds
    out = {"rate": float(any_wrong.mean()), "first_step": float(wrong[:, 0].mean()),
           "first_step_chance": float(chance0.mean()),
           "median_step": float(np.median(first[any_wrong])) if any_wrong.any() else float("nan"),
           "num": int(s0.shape[0])}
    if safe is not None:
        unsafe = ~np.asarray(safe, bool)
        out["of_unsafe"] = float(any_wrong[unsafe].mean()) if unsafe.any() else float("nan")
    return out
