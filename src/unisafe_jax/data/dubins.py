"""Offline Dubins datasets: vmapped trajectory collection, chunked rendering, splits.

Every collector rolls ``n`` trajectories of at most ``max_len`` steps in one jitted
``vmap(lax.scan)``; a trajectory ends at the first state outside the box ``|x|, |y| <= box``
(that state is its last step, so ``length >= 2``). Images are rendered afterwards for the valid
steps only, ``chunk`` images at a time, straight into the uint8 output array.

Policies (DESIGN §3):

* expert  — start uniformly in the box, inside the GT safe set (V >= threshold), heading toward
  the origin plus N(0, 1) noise; each step picks uniformly among the actions whose next state
  has GT value >= ``threshold`` (argmax of the GT next value if none). ``threshold = 0.05``
  (one step of travel) buffers the interpolation error of a 51³ grid; with 0 about 2% of
  obstacle-expert rollouts reach V < 0. Rollouts that still do are redrawn (counted in meta).
* random  — start uniformly in the box outside ``|x|, |y| < 0.5``, uniform heading, uniform actions.
* ood_only — the expert on the *bands* ground truth: safe trajectories that never enter |y| > 0.6.
* ood transitions (evaluation only) — uniform random actions from states inside ``|y| <= 0.6``
  heading toward a band; only trajectories that enter the bands are kept. ``label == -1``
  marks the steps inside the bands; the transitions into them are the OOD ones.

Labels are ``+1`` / ``-1`` from the failure margin of the setting ("obstacle": the disc,
"ood_only": the bands). Note: in the OOD-only setting the grey disc is drawn but is no failure.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from unisafe_jax.data.trajectories import Trajectories, concatenate
from unisafe_jax.envs.dubins import (DISCRETE_ACTIONS, DubinsConfig, TWO_PI, in_box, margin_fn, render,
                                     step_discrete)
from unisafe_jax.groundtruth.grid import GroundTruth

SETTINGS = {"obstacle": "obstacle", "ood_only": "bands"}   # setting -> failure


def setting_failure(setting: str) -> str:
    if setting not in SETTINGS:
        raise ValueError(f"unknown setting {setting!r}; choose one of {sorted(SETTINGS)}")
    return SETTINGS[setting]


# ----------------------------------------------------------------------------- rollouts


def _rollout(policy: Callable, key, s0, max_len: int, config: DubinsConfig):
    """One trajectory: states (T, 3), actions (T,) int32, length () int32. ``policy(k, s, prev)``
    sees the previous action (``-1`` at the first step)."""
    def body(carry, k):
        s, prev = carry
        a = policy(k, s, prev)
        return (step_discrete(s, a, config), a), (s, a)

    _, (states, acts) = jax.lax.scan(body, (s0, jnp.int32(-1)), jax.random.split(key, max_len))
    outside = ~in_box(states, config)
    length = jnp.where(outside.any(), jnp.argmax(outside) + 1, max_len).astype(jnp.int32)
    return states, acts, length


def _keep(k, prev, allowed, persistence: float):
    """True where the previous action is repeated: with probability ``persistence``, if allowed."""
    return (prev >= 0) & allowed & (jax.random.uniform(k) < persistence)


def _expert_policy(gt: GroundTruth, threshold: float, persistence: float = 0.0):
    def policy(k, s, prev):
        k_keep, k = jax.random.split(k) if persistence else (k, k)   # p = 0: the i.i.d. stream as before
        nv = gt.next_values(s)                            # (A,)
        ok = nv >= threshold
        g = jax.random.gumbel(k, nv.shape)
        pick_ok = jnp.argmax(jnp.where(ok, g, -jnp.inf))
        a = jnp.where(ok.any(), pick_ok, jnp.argmax(nv)).astype(jnp.int32)
        if not persistence:
            return a
        prev_ok = ok[jnp.maximum(prev, 0)]
        return jnp.where(_keep(k_keep, prev, prev_ok, persistence), prev, a).astype(jnp.int32)
    return policy


def _random_policy(num_actions: int, persistence: float = 0.0):
    def policy(k, s, prev):
        if not persistence:
            return jax.random.randint(k, (), 0, num_actions, dtype=jnp.int32)
        k_keep, k = jax.random.split(k)
        a = jax.random.randint(k, (), 0, num_actions, dtype=jnp.int32)
        return jnp.where(_keep(k_keep, prev, True, persistence), prev, a).astype(jnp.int32)
    return policy


@functools.partial(jax.jit, static_argnames=("max_len", "config", "threshold", "persistence"))
def _expert_rollouts(key, s0, gt: GroundTruth, max_len: int, config: DubinsConfig, threshold: float,
                     persistence: float = 0.0):
    pol = _expert_policy(gt, threshold, persistence)
    return jax.vmap(lambda k, s: _rollout(pol, k, s, max_len, config))(jax.random.split(key, s0.shape[0]), s0)


@functools.partial(jax.jit, static_argnames=("max_len", "config", "num_actions", "persistence"))
def _random_rollouts(key, s0, max_len: int, config: DubinsConfig, num_actions: int, persistence: float = 0.0):
    pol = _random_policy(num_actions, persistence)
    return jax.vmap(lambda k, s: _rollout(pol, k, s, max_len, config))(jax.random.split(key, s0.shape[0]), s0)


def _padded(rollouts, key, s0: np.ndarray, *args):
    """Run ``rollouts(key, s0, *args)`` on a power-of-two padded batch (few compilations)."""
    k = len(s0)
    pad = np.zeros((_pow2(k, 8), 3), np.float32)
    pad[:k] = s0
    pad[k:] = s0[0]
    return tuple(np.asarray(a)[:k] for a in rollouts(key, jnp.asarray(pad), *args))


# ----------------------------------------------------------------------------- start states


@jax.jit
def _gt_value_jit(gt: GroundTruth, s):
    return gt.value(s)


def _pow2(m: int, lo: int = 256) -> int:
    return max(lo, 1 << (int(m) - 1).bit_length())


def gt_values(gt: GroundTruth, states) -> np.ndarray:
    """V at states (..., 3) as numpy, through one jitted call on a power-of-two padded batch."""
    s = np.asarray(states, np.float32)
    flat = s.reshape(-1, 3)
    k = len(flat)
    pad = np.zeros((_pow2(k, 1024), 3), np.float32)
    pad[:k] = flat
    return np.asarray(_gt_value_jit(gt, jnp.asarray(pad)))[:k].reshape(s.shape[:-1])


def _sample_until(key, n: int, propose: Callable, accept: Callable, what: str, max_rounds: int = 200):
    """Rejection sampling on the host: ``propose(key, m) -> (m, 3)``, ``accept(states) -> (m,) bool``."""
    out, have = [], 0
    for r in range(max_rounds):
        cand = propose(jax.random.fold_in(key, r), _pow2(4 * (n - have)))
        cand = np.asarray(cand)[np.asarray(accept(cand))]
        out.append(cand)
        have += len(cand)
        if have >= n:
            return np.concatenate(out)[:n].astype(np.float32)
    raise RuntimeError(f"could not sample {n} {what} start states in {max_rounds} rounds (got {have})")


def _uniform_box(key, m, config: DubinsConfig):
    kp, kt = jax.random.split(key)
    p = jax.random.uniform(kp, (m, 2), minval=-config.box, maxval=config.box)
    th = jax.random.uniform(kt, (m, 1), maxval=TWO_PI)
    return jnp.concatenate([p, th], -1)


def _expert_proposals(key, m: int, config: DubinsConfig, heading_noise: float = 1.0):
    """m states uniform in the box heading toward the origin + N(0, heading_noise²)."""
    k1, k2 = jax.random.split(key)
    s = _uniform_box(k1, m, config)
    th = jnp.arctan2(-s[:, 1], -s[:, 0]) + heading_noise * jax.random.normal(k2, (m,))
    return s.at[:, 2].set(jnp.mod(th, TWO_PI))


def expert_starts(key, gt: GroundTruth, n: int, config: DubinsConfig = DubinsConfig(),
                  threshold: float = 0.0):
    """n start states with ``V >= threshold``, heading toward the origin + N(0, 1) noise."""
    return _sample_until(key, n, lambda k, m: _expert_proposals(k, m, config),
                         lambda s: gt_values(gt, s) >= threshold, "GT-safe expert")


def random_starts(key, n: int, config: DubinsConfig, inner: float = 0.5):
    """n start states uniform in the box outside the square |x|, |y| < inner, uniform heading."""
    accept = lambda s: jnp.maximum(jnp.abs(s[:, 0]), jnp.abs(s[:, 1])) >= inner
    return _sample_until(key, n, lambda k, m: _uniform_box(k, m, config), accept, "random")


# ----------------------------------------------------------------------------- assembling


def render_valid(states: np.ndarray, length: np.ndarray, size: int, failure: str, config: DubinsConfig,
                 chunk: int = 2048, progress: bool = False, desc: str = "render") -> np.ndarray:
    """Images (N, T, size, size, 3) uint8 of the valid steps (zeros past each length)."""
    n, t = states.shape[:2]
    images = np.zeros((n, t, size, size, 3), np.uint8)
    ii, tt = np.nonzero(np.arange(t)[None, :] < length[:, None])
    total = len(ii)
    chunk = max(1, min(chunk, total))
    for start in tqdm(range(0, total, chunk), desc=desc, disable=not progress, leave=False):
        sl = slice(start, min(start + chunk, total))
        s = states[ii[sl], tt[sl]]
        k = len(s)
        if k < chunk:  # pad to a fixed shape: one compilation
            s = np.concatenate([s, np.zeros((chunk - k, 3), np.float32)])
        images[ii[sl], tt[sl]] = np.asarray(render(jnp.asarray(s), size=size, failure=failure, config=config))[:k]
    return images


def _to_trajectories(states, acts, length, *, setting: str, policy: str, image_size: int,
                     config: DubinsConfig, actions, progress: bool, extra_meta=None) -> Trajectories:
    states, acts, length = np.asarray(states, np.float32), np.asarray(acts), np.asarray(length, np.int32)
    n, t = acts.shape
    valid = np.arange(t)[None, :] < length[:, None]
    failure = setting_failure(setting)
    lab = np.where(np.asarray(margin_fn(failure, config)(jnp.asarray(states))) < 0, -1, 1).astype(np.int8)
    num_a = len(actions)
    onehot = np.eye(num_a, dtype=np.float32)[acts] * valid[..., None]
    draw = "bands" if setting == "ood_only" else "obstacle"
    images = render_valid(states, length, image_size, draw, config, progress=progress, desc=f"render {policy}")
    meta = {"env": "dubins", "setting": setting, "failure": failure, "policy": policy,
            "image_size": image_size, "action_space": "discrete",
            "action_values": [float(a) for a in np.asarray(actions)], "dt": config.dt, "v": config.v,
            "max_len": t, "state_keys": ["x", "y", "theta"]}
    meta.update(extra_meta or {})
    return Trajectories(
        obs={"image": images}, action=onehot, label=np.where(valid, lab, 0).astype(np.int8),
        state=np.where(valid[..., None], states, 0.0).astype(np.float32),
        is_first=np.arange(t)[None, :].repeat(n, 0) == 0,
        is_last=np.arange(t)[None, :] == (length[:, None] - 1), length=length, meta=meta).validate(
            f"dubins {policy}")


def _check_persistence(p) -> float:
    p = float(p)
    if not 0.0 <= p < 1.0:
        raise ValueError(f"persistence must be in [0, 1), got {p}")
    return p


def _check_n(n: int, what: str) -> int:
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{what} must be a positive integer, got {n!r}")
    return int(n)


def _check_gt(gt: GroundTruth, failure: str, what: str):
    if not isinstance(gt, GroundTruth):
        raise TypeError(f"{what} needs a GroundTruth, got {type(gt).__name__}")
    if gt.failure != failure:
        raise ValueError(f"{what} needs the ground truth of failure {failure!r}, got {gt.failure!r}")


def collect_expert(key, gt: GroundTruth, n: int, config: DubinsConfig = DubinsConfig(), *,
                   max_len: int = 100, image_size: int = 128, setting: str = "obstacle",
                   threshold: float = 0.05, progress: bool = False, max_rounds: int = 20,
                   persistence: float = 0.0) -> Trajectories:
    """n GT-guided expert trajectories (see module docstring); ``gt`` must match the setting's failure.

    ``threshold`` is a buffer against interpolation error: starts need ``V >= threshold`` and the
    expert randomises among actions with ``V(next) >= threshold`` (argmax otherwise). A rollout
    that still reaches ``V < 0`` at a valid step is discarded and redrawn; the number discarded is
    recorded in ``meta["rejected"]`` (on a 51³ grid about 1 in 2000). ``persistence`` (see
    :func:`make_dubins_dataset`): the probability of repeating the previous action while it stays
    among the safe ones.
    """
    n = _check_n(n, "collect_expert: n")
    persistence = _check_persistence(persistence)
    _check_gt(gt, setting_failure(setting), "collect_expert")
    kept, have, rejected = [], 0, 0
    for r in range(max_rounds):
        k0, k1 = jax.random.split(jax.random.fold_in(key, r))
        need = n - have
        s0 = _sample_until(k0, need, lambda k, m: _expert_proposals(k, m, config),
                           lambda s: gt_values(gt, s) >= threshold, "GT-safe expert")
        st, ac, ln = _padded(_expert_rollouts, k1, s0, gt, max_len, config, float(threshold), persistence)
        valid = np.arange(max_len)[None, :] < ln[:, None]
        bad = ((gt_values(gt, st) < 0) & valid).any(1)
        rejected += int(bad.sum())
        kept.append((st[~bad], ac[~bad], ln[~bad]))
        have += int((~bad).sum())
        if have >= n:
            break
    else:
        raise RuntimeError(f"collect_expert: only {have} of {n} expert rollouts stayed GT-safe "
                           f"({rejected} rejected); is the ground truth too coarse?")
    st, ac, ln = (np.concatenate([k[i] for k in kept])[:n] for i in range(3))
    return _to_trajectories(st, ac, ln, setting=setting, policy="expert", image_size=image_size, config=config,
                            actions=gt.actions, progress=progress,
                            extra_meta={"rejected": rejected, "threshold": float(threshold),
                                        "persistence": persistence})


def collect_random(key, n: int, config: DubinsConfig = DubinsConfig(), *, max_len: int = 100,
                   image_size: int = 128, setting: str = "obstacle", actions=DISCRETE_ACTIONS,
                   progress: bool = False, persistence: float = 0.0) -> Trajectories:
    """n random-action trajectories started outside |x|, |y| < 0.5 (each step repeats the previous
    action with probability ``persistence``, else draws uniformly)."""
    n = _check_n(n, "collect_random: n")
    persistence = _check_persistence(persistence)
    setting_failure(setting)
    k0, k1 = jax.random.split(key)
    s0 = random_starts(k0, n, config)
    out = _padded(_random_rollouts, k1, s0, max_len, config, len(actions), persistence)
    return _to_trajectories(*out, setting=setting, policy="random", image_size=image_size, config=config,
                            actions=actions, progress=progress, extra_meta={"persistence": persistence})


def collect_ood_only(key, gt_bands: GroundTruth, n: int, config: DubinsConfig = DubinsConfig(), *,
                     max_len: int = 100, image_size: int = 128, progress: bool = False) -> Trajectories:
    """n safe trajectories that never enter the bands: the expert on the bands ground truth."""
    traj = collect_expert(key, gt_bands, n, config, max_len=max_len, image_size=image_size,
                          setting="ood_only", progress=progress)
    if (traj.label[traj.valid_mask()] < 0).any():
        raise RuntimeError("collect_ood_only: an expert trajectory entered the bands "
                           "(the ground truth is too coarse?)")
    return traj


def collect_ood_transitions(key, n: int, config: DubinsConfig = DubinsConfig(), *, max_len: int = 100,
                            image_size: int = 128, actions=DISCRETE_ACTIONS,
                            progress: bool = False) -> Trajectories:
    """n evaluation-only random trajectories from |y| <= band_y heading to a band, each entering it."""
    n = _check_n(n, "collect_ood_transitions: n")
    k0, k1 = jax.random.split(key)
    band = margin_fn("bands", config)

    def propose(k, m):
        ka, kb, kc = jax.random.split(k, 3)
        x = jax.random.uniform(ka, (m,), minval=-config.box, maxval=config.box)
        y = jax.random.uniform(kb, (m,), minval=-config.band_y, maxval=config.band_y)
        th = jnp.where(y >= 0, math.pi / 2, 3 * math.pi / 2) + jax.random.uniform(kc, (m,), minval=-1.0, maxval=1.0)
        return jnp.stack([x, y, jnp.mod(th, TWO_PI)], -1)

    kept, have, r = [], 0, 0
    while have < n:
        if r >= 100:
            raise RuntimeError(f"collect_ood_transitions: only {have} of {n} trajectories entered the bands")
        s0 = _sample_until(jax.random.fold_in(k0, r), 2 * (n - have) + 64, propose, lambda s: band(s) >= 0, "ood")
        st, ac, ln = _padded(_random_rollouts, jax.random.fold_in(k1, r), s0, max_len, config, len(actions))
        valid = np.arange(max_len)[None, :] < ln[:, None]
        enters = ((np.asarray(band(jnp.asarray(st))) < 0) & valid).any(1)
        kept.append((st[enters], ac[enters], ln[enters]))
        have += int(enters.sum())
        r += 1
    st, ac, ln = (np.concatenate([k[i] for k in kept])[:n] for i in range(3))
    return _to_trajectories(st, ac, ln, setting="ood_only", policy="ood_random", image_size=image_size,
                            config=config, actions=actions, progress=progress,
                            extra_meta={"evaluation_only": True})


def make_dubins_dataset(setting: str, num_expert: int, num_random: int = 0, num_calibration: int = 500, *,
                        image_size: int = 128, seed: int = 0, gt: GroundTruth | None = None,
                        config: DubinsConfig = DubinsConfig(), max_len: int = 100, num_ood_eval: int | None = None,
                        num_id_eval: int | None = None, progress: bool = False,
                        persistence: float = 0.0) -> dict[str, Trajectories]:
    """Splits {"train", "calibration", "id_eval"} (+ "ood_eval" for ood_only) of one setting.

    obstacle: train = ``num_expert`` expert + ``num_random`` random trajectories; calibration =
    ``num_calibration`` held-out trajectories of the same mixture (same expert:random ratio), all of
    them used to calibrate epsilon_hat (paper: N = 500); id_eval = ``num_id_eval`` (default
    ``max(1, num_calibration // 5)``) further held-out trajectories of the same mixture, to measure
    the in-distribution false-positive rate at epsilon_hat without taking any from calibration
    (``num_id_eval=0``: no id_eval split).
    ood_only: train = ``num_expert`` bands-expert trajectories (``num_random`` must be 0: random
    data would enter the bands); calibration = held-out ones of the same kind; ood_eval =
    ``num_ood_eval`` (default ``num_calibration``) band-entering random trajectories.
    ``gt`` is the ground truth of the setting's failure (solved on a 51³ grid if None).
    ``persistence`` p: every policy repeats its previous action with probability p (the expert
    only while it stays safe), so turns last 1 / (1 - p) steps on average instead of one step of
    3.6° (p = 0: the paper's / authors' i.i.d. choice each step). Applies to train, calibration and
    id_eval alike (one ID distribution); not to the OOD evaluation transitions.
    """
    persistence = _check_persistence(persistence)
    failure = setting_failure(setting)
    num_expert = _check_n(num_expert, "num_expert")
    num_calibration = _check_n(num_calibration, "num_calibration")
    if not isinstance(num_random, (int, np.integer)) or num_random < 0:
        raise ValueError(f"num_random must be an integer >= 0, got {num_random!r}")
    if setting == "ood_only" and num_random:
        raise ValueError("setting 'ood_only' takes no random trajectories (they would enter the bands); "
                         "pass num_random=0")
    if image_size not in (64, 128) and image_size < 8:
        raise ValueError(f"image_size must be >= 8 (64 or 128 usual), got {image_size}")
    if not isinstance(max_len, (int, np.integer)) or max_len < 2:
        raise ValueError(f"max_len must be an integer >= 2 (a transition needs two steps), got {max_len!r}")
    if gt is None:
        from unisafe_jax.groundtruth.grid import solve_dubins
        gt = solve_dubins(failure, (51, 51, 51), config)
    _check_gt(gt, failure, "make_dubins_dataset")
    base = jax.random.PRNGKey(seed)
    kw = dict(config=config, max_len=max_len, image_size=image_size, progress=progress)
    pkw = dict(kw, persistence=persistence)
    n_id = max(1, num_calibration // 5) if num_id_eval is None else int(num_id_eval)
    if n_id < 0:
        raise ValueError(f"num_id_eval must be >= 0, got {num_id_eval!r}")

    def mixture(n: int) -> tuple[int, int]:
        nr = int(round(n * num_random / (num_expert + num_random)))
        return n - nr, nr

    out = {}
    splits = [("train", (num_expert, num_random), 0), ("calibration", mixture(num_calibration), 1)]
    if n_id:
        splits.append(("id_eval", mixture(n_id), 3))
    for split, (ne, nr), tag in splits:
        key = jax.random.fold_in(base, tag)
        parts = []
        if ne:
            parts.append(collect_expert(jax.random.fold_in(key, 0), gt, ne, setting=setting, **pkw))
        if nr:
            parts.append(collect_random(jax.random.fold_in(key, 1), nr, setting=setting, **pkw))
        meta = dict(parts[0].meta, policy="mixture" if len(parts) > 1 else parts[0].meta["policy"],
                    split=split, num_expert=ne, num_random=nr, seed=seed)
        out[split] = concatenate(parts, meta=meta) if len(parts) > 1 else Trajectories(
            **{**parts[0].__dict__, "meta": meta})
    if setting == "ood_only":
        n_ood = num_calibration if num_ood_eval is None else _check_n(num_ood_eval, "num_ood_eval")
        ood = collect_ood_transitions(jax.random.fold_in(base, 2), n_ood, **kw)
        out["ood_eval"] = Trajectories(**{**ood.__dict__, "meta": dict(ood.meta, split="ood_eval", seed=seed)})
    return out


def policy_subset(traj: Trajectories, policy: str) -> Trajectories:
    """The ``expert`` or ``random`` trajectories of a split made by :func:`make_dubins_dataset`
    (its expert trajectories come first, then the random ones: ``meta["num_expert"]``,
    ``meta["num_random"]``); ``all``: ``traj`` itself. Issue 29 trains on one policy's data to tell
    what an action causes from what the expert's choice of it reveals."""
    if policy == "all":
        return traj
    if policy not in ("expert", "random"):
        raise ValueError(f"policy must be all, expert or random, got {policy!r}")
    ne, nr = traj.meta.get("num_expert"), traj.meta.get("num_random")
    if ne is None or nr is None or ne + nr != traj.num:
        raise ValueError(f"policy_subset: the split's meta does not say which of its {traj.num} trajectories are "
                         f"expert / random (num_expert {ne}, num_random {nr}): not a make_dubins_dataset split?")
    idx = np.arange(ne) if policy == "expert" else np.arange(ne, ne + nr)
    if not len(idx):
        raise ValueError(f"policy_subset: the split has no {policy} trajectories")
    return traj.select(idx)


def dataset_stats(splits: dict[str, Trajectories], gt: GroundTruth) -> dict:
    """Counts and fractions for dataset.json (fractions over valid steps of the non-eval splits)."""
    traj = {k: v.num for k, v in splits.items()}
    trans = {k: v.num_transitions for k, v in splits.items()}
    fail, unsafe, total = 0, 0, 0
    per = {}
    for name, t in splits.items():
        m = t.valid_mask()
        s = np.asarray(t.state)[m]
        f = int((np.asarray(t.label)[m] < 0).sum())
        u = int((gt_values(gt, s) < 0).sum())
        per[name] = {"fraction_failure": f / max(len(s), 1), "fraction_gt_unsafe": u / max(len(s), 1),
                     "steps": int(len(s)), "mean_length": float(np.mean(t.length))}
        if name not in ("ood_eval", "id_eval"):
            fail, unsafe, total = fail + f, unsafe + u, total + len(s)
    return {"trajectories": traj, "transitions": trans, "fraction_failure": fail / max(total, 1),
            "fraction_gt_unsafe": unsafe / max(total, 1), "per_split": per}
