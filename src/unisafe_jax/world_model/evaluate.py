"""Whole-dataset encoding and held-out evaluation of a trained world model.

Both stream the dataset through jitted fixed-size chunks of trajectories (the last chunk is
padded), so memory stays ``O(batch_size * T)`` and there is one compilation.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.metrics import binary_classification
from unisafe_jax.sharding import constrain_batch, replicate
from unisafe_jax.world_model import rssm
from unisafe_jax.world_model.config import WorldModelConfig
from unisafe_jax.world_model.model import decode, failure_margin, observe
from unisafe_jax.world_model.sampler import check_dataset


def _chunks(traj: Trajectories, config: WorldModelConfig, batch_size: int):
    """Yield (start, count, obs, action, is_first) with arrays padded to ``batch_size`` rows."""
    keys = [k for k, _, _ in config.obs_spec]
    for start in range(0, traj.num, batch_size):
        stop = min(start + batch_size, traj.num)
        pad = batch_size - (stop - start)
        take = lambda x: np.concatenate([np.asarray(x[start:stop]), np.repeat(np.asarray(x[stop - 1:stop]), pad, 0)]) \
            if pad else np.asarray(x[start:stop])
        yield start, stop - start, {k: take(traj.obs[k]) for k in keys}, take(traj.action), take(traj.is_first)


@partial(jax.jit, static_argnums=(1, 6))
def _encode_chunk(params, config, obs, action, is_first, key, sample):
    obs, action, is_first = constrain_batch((obs, action, is_first))  # sharding.data_parallel
    post, _ = observe(params, config, obs, action, is_first, key, sample)
    feat = rssm.get_feat(post)
    return {"feat": feat, "deter": post.deter, "stoch": post.stoch,
            "margin": failure_margin(params, config, feat)}


def encode_trajectories(params, config: WorldModelConfig, traj: Trajectories, batch_size: int, key,
                        sample: bool = True) -> dict[str, np.ndarray]:
    """Posterior latents of every step: feat (N, T, S + D), deter (N, T, D), stoch (N, T, S),
    margin (N, T) float32 numpy arrays (steps past ``length`` hold whatever the padded inputs
    gave; use ``traj.valid_mask()``). ``sample=False`` uses the posterior mean / mode."""
    check_dataset(config, traj)
    params = replicate(params)
    out = None
    for i, (start, count, obs, action, is_first) in enumerate(_chunks(traj, config, batch_size)):
        res = jax.device_get(_encode_chunk(params, config, obs, action, is_first,
                                           jax.random.fold_in(key, i), sample))
        if out is None:
            out = {k: np.zeros((traj.num,) + v.shape[1:], np.float32) for k, v in res.items()}
        for k, v in res.items():
            out[k][start:start + count] = v[:count]
    return out


def _image_err(config, pred: dict, obs: dict):
    """Per-step mean squared error over pixels (images in [0, 1]) or vector dims."""
    keys = config.image_keys or config.vector_keys
    errs = []
    for k in keys:
        target = obs[k].astype(jnp.float32) / 255.0 if k in config.image_keys else obs[k]
        d = pred[k] - target
        errs.append(jnp.mean(d.reshape(d.shape[:2] + (-1,)) ** 2, -1))
    return sum(errs) / len(errs)


@partial(jax.jit, static_argnums=(1, 6, 7))
def _eval_chunk(params, config, obs, action, is_first, key, context, horizon):
    obs, action, is_first = constrain_batch((obs, action, is_first))  # sharding.data_parallel
    k_obs, k_img = jax.random.split(key)
    post, _ = observe(params, config, obs, action, is_first, k_obs, False)
    feat = rssm.get_feat(post)
    margin = failure_margin(params, config, feat)
    recon_err = _image_err(config, decode(params, config, feat), obs)
    start = jax.tree_util.tree_map(lambda x: x[:, context], post)
    states, _ = rssm.imagine(params, config, start, k_img, actions=action[:, context:context + horizon],
                             sample=False)
    future = {k: v[:, context + 1:context + 1 + horizon] for k, v in obs.items()}
    img_err = _image_err(config, decode(params, config, rssm.get_feat(states)), future)
    return margin, recon_err, img_err


def evaluate_world_model(params, config: WorldModelConfig, traj: Trajectories, key, horizon: int = 20,
                         context: int = 5, batch_size: int = 16) -> dict:
    """Held-out metrics: failure accuracy / balanced accuracy (margin >= 0 predicts safe; positive =
    safe), ``recon_mse`` (posterior-mean reconstruction, per pixel in [0, 1] units, valid steps),
    ``imagination_mse`` (list of H: open-loop prior rollout with the true actions from the
    posterior at step ``context``, against frames ``context + 1 ..``; trajectories too short for a
    step are left out of it) and ``imagination_count`` per step."""
    check_dataset(config, traj)
    params = replicate(params)
    t = traj.max_len
    horizon = max(0, min(horizon, t - context - 1))
    valid = traj.valid_mask()
    margins = np.zeros((traj.num, t), np.float32)
    recon = np.zeros((traj.num, t), np.float32)
    img_sum = np.zeros(horizon)
    img_cnt = np.zeros(horizon)
    length = np.asarray(traj.length)
    for i, (start, count, obs, action, is_first) in enumerate(_chunks(traj, config, batch_size)):
        m, r, e = jax.device_get(_eval_chunk(params, config, obs, action, is_first, jax.random.fold_in(key, i),
                                             context, horizon))
        margins[start:start + count], recon[start:start + count] = m[:count], r[:count]
        ok = (context + 1 + np.arange(horizon))[None, :] < length[start:start + count, None]
        img_sum += np.sum(np.where(ok, e[:count], 0.0), 0)
        img_cnt += ok.sum(0)
    label = np.asarray(traj.label)
    cls = binary_classification(margins >= 0, label > 0, mask=valid)
    return {
        "failure_accuracy": cls["accuracy"], "failure_balanced_accuracy": cls["balanced_accuracy"],
        "failure_tpr": cls["tpr"], "failure_tnr": cls["tnr"], "failure_counts":
            {k: cls[k] for k in ("tp", "fp", "tn", "fn")},
        "recon_mse": float(recon[valid].mean()),
        "imagination_mse": (img_sum / np.maximum(img_cnt, 1)).tolist(),
        "imagination_count": img_cnt.astype(int).tolist(),
        "imagination_context": context,
    }


MIN_FAILURE_STEPS = 20     # fewer failure steps than this in a split: the failure head cannot be trusted
CHANCE_BALANCED_ACCURACY = 0.6


def failure_head_report(train: Trajectories, held: Trajectories, evaluation: dict,
                        failures_expected: bool = True) -> dict:
    """Class balance of the training and held-out splits beside the head's held-out balanced
    accuracy, with ``warnings`` (a list of sentences; empty when all is well): too few failure steps
    to learn from or to score on, or a head at chance (balanced accuracy < 0.6, e.g. "all safe").
    ``evaluation``: the dict of :func:`evaluate_world_model`. ``failures_expected=False`` (data whose
    failures are OOD only, e.g. the Dubins OOD-only setting, which never enters the bands): splits
    with no failure step are what the data are meant to be, so they raise no warning (a ``note``
    says so instead); failure steps found there are a warning (wrong labels), and a head at chance
    is one in either case."""
    def counts(t):
        lab = np.asarray(t.label)[t.valid_mask()]
        return int(np.sum(lab < 0)), int(lab.size)

    (tf, tn), (hf, hn) = counts(train), counts(held)
    bacc = evaluation.get("failure_balanced_accuracy", float("nan"))
    warn = []
    by_design = not failures_expected and tf == 0 and hf == 0 and tn > 0 and hn > 0
    if not failures_expected:
        if tf or hf:
            warn.append(f"failure steps found although this data should have none (training {tf}, held-out "
                        f"{hf}): check the data's labels")
        elif not (tn and hn):
            warn.append(f"a split has no valid step (training {tn}, held-out {hn})")
    else:
        if tf < MIN_FAILURE_STEPS:
            warn.append(f"the training split has {tf} failure steps of {tn} (< {MIN_FAILURE_STEPS}): the failure "
                        "head cannot learn the failure set; collect more failing (random) trajectories")
        if hf == 0:
            warn.append("the held-out split has no failure step: the head's balanced accuracy is undefined")
        elif hf < MIN_FAILURE_STEPS:
            warn.append(f"the held-out split has only {hf} failure steps: its balanced accuracy is noisy")
    if np.isfinite(bacc) and bacc < CHANCE_BALANCED_ACCURACY:
        c = evaluation.get("failure_counts", {})
        warn.append(f"the failure head is at chance on held-out data (balanced accuracy {bacc:.2f}; "
                    f"predicted failure on {c.get('tn', 0) + c.get('fn', 0)} of {hn} steps)")
    return {"train_failure_steps": tf, "train_steps": tn, "train_failure_fraction": tf / max(tn, 1),
            "held_failure_steps": hf, "held_steps": hn, "held_failure_fraction": hf / max(hn, 1),
            "balanced_accuracy": bacc, "warnings": warn,
            **({"note": "no failure step in either split, as the data are meant to be: this task's failures "
                        "are OOD only (the failure head learns 'safe'; the uncertainty marks the failure set)"}
               if by_design else {})}


def open_loop_frames(params, config: WorldModelConfig, traj: Trajectories, index: int, key, context: int = 5,
                     horizon: int = 20, image_key: str | None = None) -> dict[str, np.ndarray]:
    """Frames of trajectory ``index`` for a figure: ``true``, ``recon`` (posterior) and ``imagined``
    (open loop from the posterior at ``context``), each (H, h, w, 3) float in [0, 1], for steps
    ``context + 1 .. context + H``."""
    image_key = image_key or (config.image_keys[0] if config.image_keys else None)
    if image_key is None:
        raise ValueError("open_loop_frames needs an image observation")
    one = traj.select(np.array([index]))
    horizon = min(horizon, int(one.length[0]) - context - 1)
    if horizon < 1:
        raise ValueError(f"trajectory {index} (length {int(one.length[0])}) is too short for context {context}")
    obs = {k: jnp.asarray(np.asarray(one.obs[k])) for k, _, _ in config.obs_spec}
    post, _ = observe(params, config, obs, jnp.asarray(one.action), jnp.asarray(one.is_first), key, False)
    recon = decode(params, config, rssm.get_feat(post))[image_key][0]
    start = jax.tree_util.tree_map(lambda x: x[:, context], post)
    states, _ = rssm.imagine(params, config, start, key, actions=jnp.asarray(one.action)[:, context:context + horizon],
                             sample=False)
    imagined = decode(params, config, rssm.get_feat(states))[image_key][0]
    sl = slice(context + 1, context + 1 + horizon)
    return {"true": np.asarray(one.obs[image_key][0, sl]) / 255.0,
            "recon": np.clip(np.asarray(recon[sl]), 0, 1), "imagined": np.clip(np.asarray(imagined), 0, 1)}
