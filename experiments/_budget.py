"""What a Dubins experiment will cost on this device, measured before it starts.

:func:`estimate` builds the stages' real configurations (the preset's sizes and budget overrides),
times a few training steps of each trainable stage on random data of the right shapes (compilation
measured separately), and extrapolates to the planned step counts: world model (the seeds
together when there are several), uncertainty ensembles, DDQN per variant, plus the data and
evaluation work at rates measured on small batches. Every Dubins experiment prints this table
before it starts; ``--dry-run`` prints it and stops. Estimates, not promises: a stage that shares
the device with another, or whose data shape differs from the probe's, will run at another rate.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np


def _timed(fn, reps: int = 2) -> tuple[float, float]:
    """(first-call seconds, then seconds per call) of ``fn()``."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(fn())
    return first, (time.perf_counter() - t0) / reps


def world_model_rate(sizes, seeds: int) -> dict:
    """Seconds per training step of the preset's world model (``seeds`` vmapped) and its compile time."""
    from benchmarks.bench_world_model import random_dataset
    from unisafe_jax.world_model import init_train_state, make_train_chunk, train_preset, world_model_preset
    from unisafe_jax.world_model.train import init_train_states, stack_datasets

    config = world_model_preset(sizes.stage_preset, (("image", (sizes.image_size,) * 2 + (3,), "uint8"),), 3)
    tcfg = train_preset(sizes.stage_preset)
    traj = random_dataset(8, max(tcfg.seq_len + 4, 16), sizes.image_size)
    chunk = 4
    if seeds > 1:
        data, starts, w = stack_datasets(config, [traj] * seeds)
        state = init_train_states(config, tcfg, jax.random.split(jax.random.PRNGKey(0), seeds))
    else:
        from unisafe_jax.world_model import sampler
        from unisafe_jax.world_model.model import failure_class_weights

        data, starts = sampler.device_dataset(config, traj), sampler.valid_starts(traj.length)
        w = jnp.asarray(failure_class_weights(config, traj.label))
        state = init_train_state(config, tcfg, jax.random.PRNGKey(0))
    fn = make_train_chunk(config, tcfg, chunk, seeds=seeds > 1)
    box = {"s": state}

    def run():
        box["s"], m = fn(box["s"], data, starts, w)
        return m
    first, per = _timed(run)
    steps = sizes.wm_steps if sizes.wm_steps is not None else tcfg.steps
    return {"steps": steps, "compile_s": max(0.0, first - per), "step_s": per / chunk,
            "seconds": max(0.0, first - per) + steps * per / chunk}


def ensemble_rate(sizes) -> dict:
    from unisafe_jax.uncertainty import uncertainty_preset
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig, _train_chunk, data_norm, init_ensemble, _optimizer
    from unisafe_jax.uncertainty.ensemble import EnsembleTrainState
    from unisafe_jax.world_model import feat_dim, world_model_preset

    wcfg = world_model_preset(sizes.stage_preset, (("image", (sizes.image_size,) * 2 + (3,), "uint8"),), 3)
    u = uncertainty_preset(sizes.stage_preset)
    d_in, d_out = feat_dim(wcfg) + 3, wcfg.deter
    cfg = EnsembleConfig(num_members=10, d_in=d_in, d_out=d_out, hidden_mults=u.hidden_mults, batch_size=u.batch_size)
    x = np.random.default_rng(0).normal(size=(4096, d_in)).astype(np.float32)
    y = np.random.default_rng(1).normal(size=(4096, d_out)).astype(np.float32)
    params = init_ensemble(cfg, jax.random.PRNGKey(0), data_norm(x, y))
    state = EnsembleTrainState(step=jnp.zeros((), jnp.int32), params=params,
                               opt_state=_optimizer(cfg).init(params.members), key=jax.random.PRNGKey(1))
    box = {"s": state}

    def run():
        box["s"], l = _train_chunk(cfg, box["s"], (jnp.asarray(x), jnp.asarray(y), None, jnp.int32(len(x))), 20)
        return l
    first, per = _timed(run)
    steps = sizes.uq_steps if sizes.uq_steps is not None else u.steps
    return {"steps": steps, "compile_s": max(0.0, first - per), "step_s": per / 20,
            "seconds": max(0.0, first - per) + steps * per / 20}


def ddqn_rate(sizes, seeds: int) -> dict:
    """DDQN in a random world model of the preset's sizes with a K = 10 ensemble."""
    from unisafe_jax.reachability import api as R
    from unisafe_jax.reachability import ddqn
    from unisafe_jax.reachability.imagination import StartPool
    from unisafe_jax.uncertainty import Uncertainty
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig, init_ensemble
    from unisafe_jax.world_model import WorldModel, init_world_model, stoch_dim, world_model_preset

    wcfg = world_model_preset(sizes.stage_preset, (("image", (sizes.image_size,) * 2 + (3,), "uint8"),), 3)
    wm = WorldModel(wcfg, init_world_model(wcfg, jax.random.PRNGKey(0)))
    ecfg = EnsembleConfig(num_members=10, d_in=stoch_dim(wcfg) + wcfg.deter + 3, d_out=wcfg.deter)
    u = Uncertainty("jrd_abs", init_ensemble(ecfg, jax.random.PRNGKey(1)), ecfg, epsilon_hat=0.0)
    n = 256
    pool = StartPool(stoch=jnp.zeros((n, stoch_dim(wcfg))), deter=jnp.zeros((n, wcfg.deter)), priv=jnp.zeros((n, 3)))
    config = R.ReachabilityConfig(variant="unisafe", solver="ddqn", preset=sizes.stage_preset, updates=sizes.reach_updates)
    _, sc = R.resolve_solver(config, True, 3)
    envs = [R.make_env(config, wm, u, pool, True, R.dubins_box(True))[0] for _ in range(max(1, seeds))]
    chunk = 20
    if seeds > 1:
        params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[e.params for e in envs])
        env0 = envs[0]
        init = jax.jit(jax.vmap(lambda p, k: ddqn.ddqn_init(sc, env0.replace(params=p), k)))
        state = init(params, jax.random.split(jax.random.PRNGKey(2), seeds))
        fn = jax.jit(jax.vmap(lambda p, s: ddqn.ddqn_train_chunk(sc, env0.replace(params=p), s, chunk)))
        box = {"s": state}

        def run():
            box["s"], m = fn(params, box["s"])
            return m
    else:
        box = {"s": ddqn.ddqn_init(sc, envs[0], jax.random.PRNGKey(2))}

        def run():
            box["s"], m = ddqn.ddqn_train_chunk(sc, envs[0], box["s"], chunk)
            return m
    first, per = _timed(run)
    return {"steps": sc.num_updates, "compile_s": max(0.0, first - per), "step_s": per / chunk,
            "seconds": max(0.0, first - per) + sc.num_updates * per / chunk}


def estimate(sizes, seeds: int, variants: int = 2, methods: int = 1) -> dict:
    """Per-stage seconds of a Dubins experiment (``variants`` value functions and ``methods``
    uncertainty methods per seed) on this device; see the module docstring."""
    t0 = time.perf_counter()
    wm = world_model_rate(sizes, seeds)
    ens = ensemble_rate(sizes)
    dq = ddqn_rate(sizes, seeds)
    vm = seeds > 1
    rows = {
        "world_model": {**wm, "note": f"{seeds} seeds together" if vm else "one seed"},
        "uncertainty": {**ens, "seconds": ens["compile_s"] + seeds * methods * (ens["seconds"] - ens["compile_s"]),
                        "note": f"{seeds * methods} ensembles, one compilation"},
        "reachability": {**dq, "seconds": variants * (dq["seconds"] if vm else dq["compile_s"] + seeds * (
            dq["seconds"] - dq["compile_s"])), "note": f"{variants} variants" + (", seeds together" if vm else "")},
    }
    rows["total_training"] = {"seconds": sum(r["seconds"] for r in rows.values())}
    return {"device": str(jax.devices()[0]), "rows": rows, "probe_seconds": time.perf_counter() - t0}


def table(est: dict, left_out: str = "data, encoding and evaluation") -> str:
    """The estimate as printed before a run; ``left_out`` names the work the probe did not time."""
    lines = [f"Estimated wall-clock on {est['device']} (probe took {est['probe_seconds']:.0f} s; "
             f"{left_out} not included):"]
    for name, r in est["rows"].items():
        if "steps" in r:
            lines.append(f"  {name:14s} {r['steps']:>7d} steps x {1e3 * r['step_s']:7.1f} ms + compile "
                         f"{r['compile_s']:5.1f} s  = {r['seconds']:7.0f} s  ({r['note']})")
        else:
            lines.append(f"  {name:14s} {'':>52s}= {r['seconds']:7.0f} s")
    return "\n".join(lines)


__all__ = ["estimate", "table"]
