"""Does the world model's imagination drive the Dubins car? Probes of a trained model's prior.

Both probes start from the posterior at step ``context`` of held-out trajectories and read the
car's position out of every decoded frame (:func:`car_position`: the dark-pixel centroid of an
image, or the ``(x, y)`` entries of the ``pose`` vector observation of the state-observation
control), so they score what the decoder draws, not a latent:

* :func:`imagined_car_error` -- open loop with the trajectory's own actions against the true frames:
  the error where the imagined car is drawn, the share of imagined frames with no car
  (``vanished``), and the error of a car that stands still (the trivial baseline), per step.
* :func:`action_response` -- open loop with constant left / straight / right actions against the
  same actions rolled out in the true dynamics (rendered at the dataset's size): the sideways
  separation of the left and right rollouts, its sign, and the straight rollout's travel.

Positions are in metres; ``vanished`` frames are left out of an error and count as a wrong sign.

A third probe reads the latent instead of the decoder: :func:`latent_pose_probe` -- how much of the
true pose (x, y, cos theta, sin theta) a linear map of the posterior's features recovers on
held-out trajectories (R^2). A prior cannot learn what an action does to a heading its latent does
not carry (issue 29: the quick 32 px models score heading R^2 0.17-0.45, position 0.80-0.88).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.data.dubins_pose import POSE_KEY, pose_target   # the state-observation control's vector: (x, y, cos theta, sin theta)
from unisafe_jax.envs import dubins
from unisafe_jax.metrics import r_squared, ridge_fit
from unisafe_jax.world_model import decode, encode_trajectories, get_feat, imagine, observe

LEFT, STRAIGHT, RIGHT = 2, 1, 0   # indices into dubins.DISCRETE_ACTIONS = (-1.25, 0, +1.25): u > 0 turns left


def car_position(config, decoded: dict, view: float = 1.1):
    """Where the decoded frame puts the car: (xy (..., 2), drawn (...) bool).

    Image models: the darkness-weighted centroid of the first image key (NaN where no car is
    drawn); vector models: ``decoded["pose"][..., :2]`` (always drawn)."""
    from unisafe_jax.envs.dubins_render import car_centroid

    if config.image_keys:
        xy, _ = car_centroid(jnp.clip(decoded[config.image_keys[0]], 0.0, 1.0), view)
        return xy, ~jnp.isnan(xy[..., 0])
    if POSE_KEY not in decoded:
        raise ValueError(f"car_position: the model reads neither an image nor {POSE_KEY!r} "
                         f"(its keys: {sorted(decoded)})")
    xy = decoded[POSE_KEY][..., :2]
    return xy, jnp.ones(xy.shape[:-1], bool)


def _draw(meta: dict) -> str:
    """The failure geometry a dataset's frames show (the OOD-only setting draws the bands)."""
    return "bands" if meta.get("setting") == "ood_only" else "obstacle"


def _true_position(config, states, draw: str, view: float):
    """Where the true frame of each state (..., 3) shows the car, measured as :func:`car_position`
    measures decoded frames (the rendered centroid for image models)."""
    if not config.image_keys:
        return jnp.asarray(states)[..., :2]
    from unisafe_jax.envs.dubins_render import car_centroid

    img = dubins.render(jnp.asarray(states), size=config.image_size, failure=draw)
    xy, _ = car_centroid(img, view)
    return xy


def _batches(n: int, batch_size: int):
    for start in range(0, n, batch_size):
        idx = np.arange(start, min(start + batch_size, n))
        yield idx, np.concatenate([idx, np.repeat(idx[-1:], batch_size - len(idx))])


def _obs(config, traj, idx) -> dict:
    return {k: jnp.asarray(np.asarray(traj.obs[k])[idx]) for k, _, _ in config.obs_spec}


@functools.partial(jax.jit, static_argnames=("wm_config", "context", "h", "draw", "view"))
def _car_chunk(params, obs, action, is_first, states, k, *, wm_config, context, h, draw, view):
    post, _ = observe(params, wm_config, obs, action, is_first, k, sample=False)
    start = jax.tree_util.tree_map(lambda x: x[:, context], post)
    imag_states, _ = imagine(params, wm_config, start, k, actions=action[:, context:context + h], sample=False)
    xy_i, drawn = car_position(wm_config, decode(params, wm_config, get_feat(imag_states)), view)
    xy_r, drawn_r = car_position(wm_config, decode(params, wm_config, get_feat(post)), view)
    xy_t = _true_position(wm_config, states, draw, view)                   # (B, T, 2)
    future = xy_t[:, context + 1:context + 1 + h]
    err = jnp.linalg.norm(xy_i - future, axis=-1)
    rec = jnp.linalg.norm(xy_r[:, context + 1:context + 1 + h] - future, axis=-1)
    still = jnp.linalg.norm(xy_t[:, context:context + 1] - future, axis=-1)
    return err, drawn, rec, drawn_r[:, context + 1:context + 1 + h], still, ~jnp.isnan(future[..., 0])


def imagined_car_error(wm_params, wm_config, traj, key, *, context: int = 5, horizon: int = 20,
                       steps=(1, 5, 10, 20), batch_size: int = 32, view: float = 1.1) -> dict:
    """Car position error of open-loop imagination with the trajectories' own actions, per step.

    Returns lists over ``steps`` (1-based imagined steps that some trajectory reaches):
    ``error_m`` -- mean error over the frames where the imagined car is drawn; ``vanished`` -- share
    of imagined frames with no car; ``still_m`` -- error of a car standing at its step-``context``
    position (the baseline a model that learnt no motion scores); ``recon_error_m`` -- the
    posterior reconstruction's error (perception alone); ``count`` -- trajectories scored."""
    length = np.asarray(traj.length)
    h = int(min(horizon, traj.max_len - context - 1))
    if h < 1:
        raise ValueError(f"imagined_car_error: trajectories of {traj.max_len} steps are too short for context {context}")
    meta = dict(traj.meta)

    draw = _draw(meta)
    parts = []
    for i, (idx, padded) in enumerate(_batches(traj.num, batch_size)):
        res = jax.device_get(_car_chunk(wm_params, _obs(wm_config, traj, padded),
                                        jnp.asarray(np.asarray(traj.action)[padded]),
                                        jnp.asarray(np.asarray(traj.is_first)[padded]),
                                        jnp.asarray(np.asarray(traj.state)[padded]), jax.random.fold_in(key, i),
                                        wm_config=wm_config, context=context, h=h, draw=draw, view=view))
        m = len(idx)
        reach = (context + 1 + np.arange(h))[None, :] < length[idx, None]
        parts.append([r[:m] for r in res] + [reach])
    err, drawn, rec, drawn_r, still, true_ok, reach = (np.concatenate(x) for x in zip(*parts))
    ok = reach & true_ok
    out = {"steps": [], "error_m": [], "vanished": [], "still_m": [], "recon_error_m": [], "count": []}
    for s_ in steps:
        j = s_ - 1
        if j >= h or not ok[:, j].any():
            continue
        sel = ok[:, j]
        d = sel & drawn[:, j]
        out["steps"].append(int(s_))
        out["error_m"].append(float(np.mean(err[d, j])) if d.any() else float("nan"))
        out["vanished"].append(float(1.0 - np.mean(drawn[sel, j])))
        out["still_m"].append(float(np.mean(still[sel, j])))
        dr = sel & drawn_r[:, j]
        out["recon_error_m"].append(float(np.mean(rec[dr, j])) if dr.any() else float("nan"))
        out["count"].append(int(sel.sum()))
    out["context"] = context
    return out


@functools.partial(jax.jit, static_argnames=("wm_config", "context", "horizon", "draw", "view", "dubins_config"))
def _response_chunk(params, obs, action, is_first, s0, k, *, wm_config, context, horizon, draw, view, dubins_config):
    post, _ = observe(params, wm_config, obs, action, is_first, k, sample=False)
    start = jax.tree_util.tree_map(lambda x: x[:, context], post)
    xy0_m, _ = car_position(wm_config, decode(params, wm_config, get_feat(start)), view)
    b = s0.shape[0]
    imag, drawn, true, inside = [], [], [], []
    for a in range(3):
        seq = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32)[a], (b, horizon, 3))
        st, _ = imagine(params, wm_config, start, k, actions=seq, sample=False)
        xy, d = car_position(wm_config, decode(params, wm_config, get_feat(st)), view)
        imag.append(xy), drawn.append(d)

        def body(s, _):
            s = dubins.step_discrete(s, jnp.full((b,), a, jnp.int32), dubins_config)
            return s, s
        _, ts = jax.lax.scan(body, s0, None, length=horizon)
        ts = jnp.swapaxes(ts, 0, 1)                                            # (B, H, 3)
        true.append(_true_position(wm_config, ts, draw, view))
        inside.append(jnp.all(dubins.in_box(ts, dubins_config), -1))
    xy0_t = _true_position(wm_config, s0, draw, view)
    return jnp.stack(imag), jnp.stack(drawn), jnp.stack(true), jnp.all(jnp.stack(inside), 0), xy0_m, xy0_t


def action_response(wm_params, wm_config, traj, key, *, context: int = 5, horizon: int = 10,
                    steps=(5, 10), batch_size: int = 32, view: float = 1.1,
                    dubins_config: dubins.DubinsConfig = dubins.DubinsConfig()) -> dict:
    """What a constant action does in imagination vs in the true dynamics.

    From the posterior at step ``context`` of every held-out trajectory long enough, imagine
    ``horizon`` steps of all-left, all-straight and all-right; roll the same actions out from the
    true state at ``context`` (rendered at the model's size). Starts whose true rollouts leave the
    box within the horizon are left out (the car would leave the frame). With ``n`` the normal to
    the start heading (pointing left), the sideways separation is ``(p_left - p_right) . n``.

    Returns lists over ``steps``: ``separation_m`` / ``true_separation_m`` (means), ``ratio`` (their
    quotient), ``sign_accuracy`` (share of starts whose imagined separation has the true sign; a
    vanished car counts as wrong), ``forward_m`` / ``true_forward_m`` (the straight rollout's travel
    along the start heading from the step-``context`` position), ``vanished`` (share of the three
    rollouts' frames with no car); ``count`` (starts scored)."""
    length = np.asarray(traj.length)
    meta = dict(traj.meta)
    s_idx = np.asarray(steps) - 1
    if np.any(s_idx < 0) or np.any(s_idx >= horizon):
        raise ValueError(f"action_response: steps {tuple(steps)} must lie in 1..horizon={horizon}")

    draw = _draw(meta)
    parts = []
    for i, (idx, padded) in enumerate(_batches(traj.num, batch_size)):
        s0 = np.asarray(traj.state)[padded, context]
        res = jax.device_get(_response_chunk(wm_params, _obs(wm_config, traj, padded),
                                             jnp.asarray(np.asarray(traj.action)[padded]),
                                             jnp.asarray(np.asarray(traj.is_first)[padded]), jnp.asarray(s0),
                                             jax.random.fold_in(key, i), wm_config=wm_config, context=context,
                                             horizon=horizon, draw=draw, view=view, dubins_config=dubins_config))
        m = len(idx)
        keep = (length[idx] > context) & res[3][:m]
        parts.append((res[0][:, :m], res[1][:, :m], res[2][:, :m], keep, res[4][:m], res[5][:m], s0[:m]))
    imag, drawn, true, keep, xy0_m, xy0_t, s0 = (np.concatenate(x, axis=1 if j < 3 else 0)
                                                  for j, x in enumerate(zip(*parts)))
    keep &= ~np.isnan(xy0_t[:, 0]) & ~np.isnan(true[..., 0]).any((0, 2))
    th = s0[:, 2]
    normal = np.stack([-np.sin(th), np.cos(th)], -1)[:, None]                       # (N, 1, 2)
    ahead = np.stack([np.cos(th), np.sin(th)], -1)[:, None]
    sep = np.sum((imag[LEFT] - imag[RIGHT]) * normal, -1)                            # (N, H)
    sep_t = np.sum((true[LEFT] - true[RIGHT]) * normal, -1)
    fwd = np.sum((imag[STRAIGHT] - xy0_m[:, None]) * ahead, -1)
    fwd_t = np.sum((true[STRAIGHT] - xy0_t[:, None]) * ahead, -1)
    both = drawn[LEFT] & drawn[RIGHT]
    out = {"steps": [], "separation_m": [], "true_separation_m": [], "ratio": [], "sign_accuracy": [],
           "forward_m": [], "true_forward_m": [], "vanished": [], "count": int(keep.sum()), "context": context,
           "horizon": horizon}
    if not keep.any():
        return out
    for s_, j in zip(steps, s_idx):
        k = keep
        ok = k & both[:, j]
        right_sign = ok & (np.sign(np.nan_to_num(sep[:, j])) == np.sign(sep_t[:, j]))
        mean_sep = float(np.mean(sep[ok, j])) if ok.any() else float("nan")
        mean_true = float(np.mean(sep_t[k, j]))
        okf = k & drawn[STRAIGHT][:, j]
        out["steps"].append(int(s_))
        out["separation_m"].append(mean_sep)
        out["true_separation_m"].append(mean_true)
        out["ratio"].append(mean_sep / mean_true if mean_true else float("nan"))
        out["sign_accuracy"].append(float(right_sign[k].mean()))
        out["forward_m"].append(float(np.mean(fwd[okf, j])) if okf.any() else float("nan"))
        out["true_forward_m"].append(float(np.mean(fwd_t[k, j])))
        out["vanished"].append(float(1.0 - drawn[:, k, j].mean()))
    return out


def _features_and_pose(wm_params, wm_config, traj, key, batch_size: int):
    """Posterior-mean features and the true pose (x, y, cos, sin) of every valid step: (M, F), (M, 4)."""
    state = np.asarray(traj.state, np.float64)
    if state.ndim != 3 or state.shape[-1] != 3:
        raise ValueError(f"latent_pose_probe: trajectories need a Dubins state (N, T, 3) = (x, y, theta), "
                         f"got state of shape {state.shape}")
    feat = encode_trajectories(wm_params, wm_config, traj, batch_size, key, sample=False)["feat"]   # (N, T, F)
    target = pose_target(state)
    valid = np.asarray(traj.valid_mask(), bool)
    return np.asarray(feat, np.float64)[valid], target[valid]


def latent_pose_probe(wm_params, wm_config, traj, key, *, fit_traj=None, fit_fraction: float = 0.5,
                      ridge: float = 1e-2, batch_size: int = 32) -> dict:
    """Linear (ridge) probe of the true pose from the posterior features.

    The posterior means of every valid step (features ``(M, F)``) are regressed onto (x, y, cos theta,
    sin theta) by ridge regression (features standardised, bias unpenalised, penalty ``ridge`` times
    the number of fitting rows), fitted on ``fit_traj`` (e.g. the world model's training
    trajectories) and scored on ``traj``; without ``fit_traj``, fitted on the first ``fit_fraction``
    of ``traj``'s trajectories and scored on the rest. Returns ``r2`` {x, y, cos, sin} on the scored
    steps, ``position_r2`` (mean of x, y), ``heading_r2`` (mean of cos, sin) and the ``fit_steps`` /
    ``score_steps`` counts."""
    if fit_traj is None:
        if not 0.0 < fit_fraction < 1.0:
            raise ValueError(f"latent_pose_probe: fit_fraction must lie in (0, 1), got {fit_fraction}")
        if traj.num < 2:
            raise ValueError(f"latent_pose_probe: needs >= 2 trajectories (fit and score), got {traj.num}")
        n_fit = min(traj.num - 1, max(1, int(round(fit_fraction * traj.num))))
        fit_traj, traj = traj.select(np.arange(n_fit)), traj.select(np.arange(n_fit, traj.num))
    xf, yf = _features_and_pose(wm_params, wm_config, fit_traj, key, batch_size)
    xs, ys = _features_and_pose(wm_params, wm_config, traj, jax.random.fold_in(key, 1), batch_size)
    r2 = r_squared(ridge_fit(xf, yf, ridge)(xs), ys)
    names = ("x", "y", "cos", "sin")
    return {"r2": {k: float(v) for k, v in zip(names, r2)}, "position_r2": float(np.mean(r2[:2])),
            "heading_r2": float(np.mean(r2[2:])), "fit_steps": int(len(xf)), "score_steps": int(len(xs))}


def dubins_probes(context: int = 5, horizon: int = 20) -> dict:
    """The Dubins probes as :func:`unisafe_jax.world_model.evaluate_model` takes them:
    ``car_error`` (:func:`imagined_car_error`, steps 1 / 5 / 10 / 20) and ``action_response``
    (:func:`action_response`, steps 5 / 10). (:func:`latent_pose_probe` needs the training
    trajectories too: the pipelines call it themselves.)"""
    def car(params, config, traj, key):
        if int(np.max(traj.length)) <= context + 1:
            return None
        return imagined_car_error(params, config, traj, key, context=context, horizon=horizon)

    def response(params, config, traj, key):
        return action_response(params, config, traj, key, context=context, horizon=10, steps=(5, 10))
    return {"car_error": car, "action_response": response}


__all__ = ["imagined_car_error", "action_response", "latent_pose_probe", "car_position", "dubins_probes", "POSE_KEY"]
