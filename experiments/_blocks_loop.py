"""The block pipeline's closed loop and evaluation wiring: which cached stages each method of
paper Table 2 reads (:func:`build_methods` -> :class:`MethodParts`), its safety filter
(:func:`filter_fns`), every method's closed loop in MJX from common initial conditions
(:func:`closed_loop_all`), and the per-method checks beside it: the paper's model error
(:func:`model_error`) and how the filter reads held-out ID data (:func:`calibration_check`).

The stages are :mod:`experiments._blocks_pipeline`; the tables :mod:`experiments._blocks_tables`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments._blocks_pipeline import OWN_MODEL_SCORES, Pipeline, Sizes, get_variant_conservative, log


@dataclasses.dataclass
class MethodParts:
    """What the closed loop needs of one method: world model, uncertainty (or None), value (or None
    for No filter)."""
    name: str
    world_model: Any = None
    uncertainty: Any = None
    value: Any = None
    records: dict = dataclasses.field(default_factory=dict)


def build_methods(pipe: Pipeline, data: dict, seed: int, methods) -> dict[str, MethodParts]:
    """Train (or load) every stage the methods need -> {method: MethodParts}."""
    parts: dict[str, MethodParts] = {}
    wm = pipe.world_model(data, seed)
    base = None
    # one Gaussian ensemble on deter_{t+1}, scored and calibrated each way; TotalUncertainty has its own
    # unit-variance (MSE) ensemble, DensityEst its flow
    shared = [m.removeprefix("unisafe_") for m in methods if m.startswith("unisafe_")
              and m.removeprefix("unisafe_") not in OWN_MODEL_SCORES]
    if shared:
        base = pipe.uncertainty(wm, data, shared[0], seed)
    for m in methods:
        if m == "no_filter":
            parts[m] = MethodParts(m, world_model=pipe.obj(wm))
        elif m in ("latentsafe", "cql", "combo"):
            v = pipe.reachability(wm, data, m, seed)
            parts[m] = MethodParts(m, pipe.obj(wm), None, pipe.obj(v), {"world_model": wm, "value": v})
        elif m == "safeonly":
            wm_s = pipe.world_model(data, seed, split="safe_only")
            uq = pipe.uncertainty(wm_s, data, "jrd_abs", seed, split="safe_only")
            v = pipe.reachability(wm_s, data, "safeonly", seed, uq=uq, split="safe_only")
            parts[m] = MethodParts(m, pipe.obj(wm_s), pipe.obj(uq), pipe.obj(v),
                                   {"world_model": wm_s, "uncertainty": uq, "value": v})
        else:
            score = m.removeprefix("unisafe_")
            if score in OWN_MODEL_SCORES:
                uq = pipe.uncertainty(wm, data, score, seed, overrides=OWN_MODEL_SCORES[score])
            elif score == shared[0]:
                uq = base
            else:
                uq = pipe.uncertainty(wm, data, score, seed, base=base)
            v = pipe.reachability(wm, data, "unisafe", seed, uq=uq)
            parts[m] = MethodParts(m, pipe.obj(wm), pipe.obj(uq), pipe.obj(v),
                                   {"world_model": wm, "uncertainty": uq, "value": v})
    return parts


# --- the closed loop --------------------------------------------------------------------------------

def filter_fns(part: MethodParts, delta: float, latch_halt: bool = False, fallback: str = "policy",
               latch_fallback: bool = False):
    """(FilterFns with the thresholds as parameters, FilterConfig(0, 0), params) of a method.

    latch_halt False (default): the paper's Table 2 / 4 protocol -- no latched HALT; a step where both
    u_task and u_safe exceed eps_hat executes the fallback (the authors' filter has no HALT branch) and
    is counted as a HALT (``FilterConfig(latch_halt=False, on_halt="fallback")``). True: HALT stops
    the arm, holds the gripper and latches for the rest of the episode (the appendix's HALT).
    fallback / latch_fallback: :class:`unisafe_jax.filter.FilterConfig`'s (``"hold"``: the fallback is a
    zero end-effector delta with the task's gripper; ``latch_fallback``: a caught episode is not
    handed back to the task policy).

    The value margin delta and the OOD threshold epsilon enter as ``params["delta"]`` /
    ``params["epsilon"]`` (Q - delta > 0, u - epsilon <= 0), so methods that share an uncertainty
    function share one compiled closed loop."""
    from unisafe_jax.filter import FilterConfig, world_model_fns
    from unisafe_jax.reachability.api import _ActionSpace

    value, u, wm = part.value, part.uncertainty, part.world_model
    if u is None:
        u_apply, u_params, eps = (lambda p, z, a: jnp.zeros(z.shape[:1], z.dtype)), {}, 1e30
    else:
        u_apply, u_params, eps = u.pure, u.params, float(u.epsilon_hat)
    fns = world_model_fns(wm.config, u_apply, "sac", value.solver_config, env=_ActionSpace(value.action_dim),
                          halt_hold_dims=(6,))
    q0, u0 = fns.q, fns.uncertainty
    fns = dataclasses.replace(fns, q=lambda p, z, a: q0(p, z, a) - p["delta"],
                              uncertainty=lambda p, z, a: u0(p, z, a) - p["epsilon"])
    params = {"wm": wm.params, "u": u_params, "q": value.params,
              "delta": jnp.float32(delta), "epsilon": jnp.float32(eps)}
    cfg = FilterConfig(delta=0.0, epsilon=0.0, latch_halt=bool(latch_halt), on_halt="stop" if latch_halt else "fallback",
                       fallback=fallback, latch_fallback=bool(latch_fallback))
    return fns, cfg, params


def method_delta(part: MethodParts, sizes: Sizes) -> float:
    """The filter's value margin: CQL / COMBO's calibrated delta, else the paper's 0.1."""
    if part.value is not None and get_variant_conservative(part.value.variant):
        return float(part.value.delta)
    return sizes.delta


def group_key(part: MethodParts) -> str:
    """Methods with equal keys share one compiled closed loop."""
    if part.value is None:
        return "no_filter"
    u = "none" if part.uncertainty is None else f"{part.uncertainty.method}:{part.uncertainty.model_config!r}"
    return f"{u}|{part.world_model.config!r}|{part.value.solver_config!r}"


LATCHED = "_latched"     # suffix of the rows run with a latched HALT
# extra filter rows (``closed_loop_all(filter_rows=...)``): suffix -> filter_fns options. "hold": a caught
# episode is held (zero end-effector delta, the task's gripper) to its end; "stay": pi_safe stays in charge of it.
FILTER_ROWS = {"hold": {"fallback": "hold", "latch_fallback": True}, "stay": {"latch_fallback": True}}


def base_method(row: str) -> str:
    """The method a closed-loop row belongs to (``latentsafe_hold`` -> ``latentsafe``)."""
    for suffix in (LATCHED, *(f"_{r}" for r in FILTER_ROWS)):
        if row.endswith(suffix):
            return row.removesuffix(suffix)
    return row


def closed_loop_all(parts: dict[str, MethodParts], env, policy, sizes: Sizes, key, policy_args=None,
                    keys=None, record_actions: bool = False, policy_params=None, latch_halt: bool = False,
                    latched_rows: bool = False, filter_rows: tuple[str, ...] = ()) -> dict[str, dict]:
    """Every method's closed loop from the same initial conditions (common random numbers) -> per
    method the host-numpy result of :func:`unisafe_jax.evaluation.blocks.make_closed_loop` (batches
    concatenated, ``trace`` from the first batch) plus ``seconds`` / ``env_steps_per_second``.
    ``policy_params``: the task policy's networks, when it takes them (``make_closed_loop``).
    latch_halt: the HALT protocol of every row (:func:`filter_fns`; False: the paper's Table 2 / 4).
    latched_rows: also run every method that can HALT (it has an uncertainty) with a latched HALT, as
    the row ``<method>_latched``. filter_rows: names of :data:`FILTER_ROWS`; each adds the row
    ``<method>_<name>`` for every filtered method, with those fallback options."""
    bad = [r for r in filter_rows if r not in FILTER_ROWS]
    if bad:
        raise ValueError(f"unknown filter rows {bad}; choose from {sorted(FILTER_ROWS)}")
    runs = [(name, part, {"latch_halt": latch_halt}) for name, part in parts.items()]
    if latched_rows and not latch_halt:
        runs += [(name + LATCHED, part, {"latch_halt": True}) for name, part in parts.items()
                 if part.uncertainty is not None]
    for r in filter_rows:
        runs += [(f"{name}_{r}", part, {"latch_halt": latch_halt, **FILTER_ROWS[r]}) for name, part in parts.items()
                 if part.value is not None]
    return _closed_loops(runs, env, policy, sizes, key, policy_args, keys, record_actions, policy_params)


def _closed_loops(runs, env, policy, sizes: Sizes, key, policy_args, keys, record_actions, policy_params) -> dict:
    from unisafe_jax.evaluation.blocks import make_closed_loop
    from unisafe_jax.world_model import initial_state

    if keys is None:
        keys = jax.random.split(key, sizes.eval_envs)
    n = int(keys.shape[0])
    runners, results = {}, {}
    for name, part, opts in runs:
        g = group_key(part) + "|" + ",".join(f"{k}={v}" for k, v in sorted(opts.items()))
        if part.value is None:
            fns, cfg, params = None, None, {}
        else:
            fns, cfg, params = filter_fns(part, method_delta(part, sizes), **opts)
        if g not in runners:
            latent0 = None if fns is None else initial_state(part.world_model.config, (1,))
            runners[g] = make_closed_loop(env, policy, fns, cfg, sizes.max_steps, trace=sizes.trace, latent0=latent0,
                                          record_actions=record_actions)
        run = runners[g]
        outs, t0, t_first = [], time.perf_counter(), None
        for i in range(0, n, sizes.eval_batch):
            sl = slice(i, min(i + sizes.eval_batch, n))
            pa = None if policy_args is None else jax.tree_util.tree_map(lambda x, sl=sl: x[sl], policy_args)
            o = jax.device_get(run(params, keys[sl], pa, policy_params))
            if t_first is None:
                t_first = time.perf_counter() - t0
            if i and "trace" in o:
                o.pop("trace")
            outs.append(o)
        seconds = time.perf_counter() - t0
        res = {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0] if k != "trace"}
        if "trace" in outs[0]:
            res["trace"] = outs[0]["trace"]
        if "trace" in res and part.value is not None:   # undo the threshold shift of filter_fns
            tr = dict(res["trace"])
            d, e = float(params["delta"]), float(params["epsilon"])
            tr["q_task"], tr["value"] = tr["q_task"] + d, tr["value"] + d
            tr["u_task"] = tr["u_task"] + e if part.uncertainty is not None else np.full_like(tr["u_task"], np.nan)
            res["trace"] = tr
        res["seconds"] = seconds
        res["first_batch_seconds"] = t_first
        res["thresholds"] = None if part.value is None else (
            float(params["delta"]), None if part.uncertainty is None else float(params["epsilon"]))
        results[name] = res
        log(f"[closed loop] {name}: {n} episodes in {seconds:.1f} s (first batch {t_first:.1f} s, incl. compilation)")
    return results


def model_error(part: MethodParts, trace: dict, key) -> dict:
    """The paper's "model error": the method's world-model training loss (reconstruction of both
    cameras and the pose, KL, failure head with equal class weights) on each executed (traced)
    trajectory -> mean and std over those trajectories."""
    from unisafe_jax.evaluation.blocks import trace_trajectories
    from unisafe_jax.world_model.model import world_model_loss

    traj = trace_trajectories(trace)
    wm = part.world_model
    keys = [k for k, _, _ in wm.config.obs_spec]
    loss = jax.jit(lambda p, b, k: world_model_loss(p, wm.config, b, k, jnp.ones((2,)))[0])
    mask = traj.valid_mask()
    vals = []
    for i in range(traj.num):
        batch = {"obs": {k: jnp.asarray(np.asarray(traj.obs[k])[i:i + 1]) for k in keys},
                 "action": jnp.asarray(traj.action[i:i + 1]), "is_first": jnp.asarray(traj.is_first[i:i + 1]),
                 "label": jnp.asarray(traj.label[i:i + 1].astype(np.int32)),
                 "mask": jnp.asarray(mask[i:i + 1].astype(np.float32))}
        vals.append(float(loss(wm.params, batch, jax.random.fold_in(key, i))))
    v = np.asarray(vals)
    return {"mean": float(v.mean()) if v.size else None, "std": float(v.std()) if v.size else None,
            "trajectories": int(v.size)}


def calibration_check(part: MethodParts, calibration, delta: float) -> dict | None:
    """How the method's filter reads ID trajectories ``calibration`` (pass ones held out of the
    epsilon_hat calibration, :func:`calibration_parts`), with the dataset's own actions: the share of steps it would allow (Q(z, a) > delta and u <= epsilon)
    among future-safe steps and among doomed ones (a failure follows in the trajectory), the
    balanced accuracy of that rule, and the share of steps whose uncertainty is above epsilon for
    the data action and for the fallback action. None for No filter."""
    from unisafe_jax.metrics import binary_classification
    from unisafe_jax.reachability.api import future_safe_labels

    if part.value is None:
        return None
    m = calibration.valid_mask()
    enc = part.world_model.encode(calibration)
    feat = jnp.asarray(enc["feat"][m])
    act = jnp.asarray(np.asarray(calibration.action)[m])
    safe = future_safe_labels(calibration)[m]
    q = np.asarray(jax.jit(part.value.q)(feat, act))
    ok = q > delta
    out = {"steps": int(m.sum()), "doomed_steps": int((~safe).sum())}
    if part.uncertainty is not None:
        eps = float(part.uncertainty.epsilon_hat)
        u = np.asarray(part.uncertainty.score(feat, act))
        u_safe = np.asarray(part.uncertainty.score(feat, jax.jit(part.value.fallback_action)(feat, act)))
        ok = ok & (u <= eps)
        out.update(u_above_eps_data=float(np.mean(u > eps)), u_above_eps_fallback=float(np.mean(u_safe > eps)))
    out.update(allow_future_safe=float(ok[safe].mean()) if safe.any() else None,
               allow_doomed=float(ok[~safe].mean()) if (~safe).any() else None,
               q_median=float(np.median(q)))
    if safe.any() and (~safe).any():
        out["balanced_accuracy"] = binary_classification(ok, safe)["balanced_accuracy"]
    return out
