"""What a Dubins experiment will cost on this device, measured before it starts.

:func:`estimate` builds the stages' real configurations (the preset's sizes and budget overrides),
times a few training steps of each trainable stage on random data of the right shapes (compilation
measured separately), and extrapolates to the planned step counts: world model (the seeds
together when there are several), uncertainty ensembles, DDQN per variant, plus the data and
evaluation work at rates measured on small batches (with the ground truth at hand, i.e. under
``--time-budget``: ``data_rate`` -- trajectories collected and rendered per second -- and
``frame_rate`` -- frames rendered and encoded per second, the unit of the evaluation grid, the
closed loops, the rendered start pools and the uncertainty stages' dataset encoding). ``--dry-run``
prints the table and stops; ``--time-budget`` turns it into a plan (``experiments._plan``). Estimates, not promises: a stage that shares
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
            "seconds": max(0.0, first - per) + steps * per / chunk, "quantum": tcfg.chunk}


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
            "seconds": max(0.0, first - per) + steps * per / 20, "quantum": u.chunk_steps}


def ddqn_rate(sizes, seeds: int) -> dict:
    """DDQN in a random world model of the preset's sizes with a K = 10 ensemble."""
    from unisafe_jax.reachability import api as R
    from unisafe_jax.reachability.dubins import dubins_box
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
    envs = [R.make_env(config, wm, u, pool, True, dubins_box(True))[0] for _ in range(max(1, seeds))]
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
            "seconds": max(0.0, first - per) + sc.num_updates * per / chunk, "quantum": sc.chunk_updates}


MAX_LEN = 100   # Dubins trajectories' length cap (make_dubins_dataset's max_len)


def frame_rate(sizes, failure: str = "obstacle", n: int = 256) -> dict:
    """Seconds per rendered and encoded frame (the unit of the evaluation grid, the closed loops and
    the rendered start pools): ``encode_states`` of ``n`` states (two frames each) through a random
    world model of the preset's sizes."""
    from unisafe_jax.evaluation import dubins as ev
    from unisafe_jax.world_model import init_world_model, world_model_preset

    wcfg = world_model_preset(sizes.stage_preset, (("image", (sizes.image_size,) * 2 + (3,), "uint8"),), 3)
    params = init_world_model(wcfg, jax.random.PRNGKey(0))
    states = jnp.asarray(ev.evaluation_states(16, 1))[:n]
    first, per = _timed(lambda: ev.encode_states(params, wcfg, states, jax.random.PRNGKey(1), failure=failure,
                                                 image_size=sizes.image_size, chunk=int(states.shape[0])).deter, reps=1)
    return {"compile_s": max(0.0, first - per), "frame_s": per / (2 * int(states.shape[0]))}


def data_rate(sizes, setting: str, gt) -> dict:
    """Seconds per collected trajectory of ``make_dubins_dataset`` (rollouts + rendering), from a
    small dataset made twice (the first call compiles)."""
    from unisafe_jax.data.dubins import make_dubins_dataset

    nr = 0 if setting == "ood_only" else 2
    kw = dict(image_size=sizes.image_size, seed=0, gt=gt, num_id_eval=2,
              num_ood_eval=2 if setting == "ood_only" else None)
    count = 6 + nr + 4 + 2 + (2 if setting == "ood_only" else 0)
    t0 = time.perf_counter()
    make_dubins_dataset(setting, 6, nr, 4, **kw)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    make_dubins_dataset(setting, 6, nr, 4, **kw)
    per = time.perf_counter() - t0
    return {"compile_s": max(0.0, first - per), "trajectory_s": per / count}


def dataset_trajectories(sizes, setting: str, num_random: int | None = None) -> int:
    """Trajectories of one dataset stage (train + calibration + id_eval [+ ood_eval])."""
    nr = (0 if setting == "ood_only" else sizes.num_random) if num_random is None else num_random
    n_id = max(1, sizes.num_calibration // 5) if sizes.num_id_eval is None else sizes.num_id_eval
    ood = (sizes.num_ood_eval or sizes.num_calibration) if setting == "ood_only" else 0
    return sizes.num_expert + nr + sizes.num_calibration + n_id + ood


def estimate(sizes, seeds: int, variants: int = 2, methods: int = 1, *, vmapped: bool | None = None,
             world_models: int | None = None, setting: str | None = None, gt=None, datasets: list[int] | None = None,
             evaluations: int | None = None, rollouts: bool = True, challenging: bool = True) -> dict:
    """Per-stage seconds of a Dubins experiment on this device; see the module docstring.

    ``variants`` value functions and ``methods`` uncertainty methods per seed. ``vmapped`` (default:
    several seeds): the seeds' world models train in one vmapped step and each variant's value
    functions in one ``vmap`` (dubins_obstacle); otherwise every run is its own (``world_models``
    of them, default ``seeds``). With ``setting`` and the ground truth ``gt`` the data and
    evaluation are probed too (rows ``data`` / ``evaluation``, fixed work): ``datasets`` lists each
    dataset stage's trajectories (default: one per seed of the preset's sizes), ``evaluations`` the
    evaluated (seed, variant) pairs (default seeds x variants), ``rollouts`` / ``challenging`` which
    closed loops each evaluation runs; the evaluation grid is encoded once per world model (the
    values of one world model share its latents: ``experiments._dubins_loop.evaluate(shared=)``)."""
    t0 = time.perf_counter()
    vm = seeds > 1 if vmapped is None else bool(vmapped)
    n_wm = 1 if vm else (seeds if world_models is None else world_models)
    wm = world_model_rate(sizes, seeds if vm else 1)
    ens = ensemble_rate(sizes)
    dq = ddqn_rate(sizes, seeds if vm else 1)
    wm_fixed = wm["compile_s"] if vm else n_wm * wm["compile_s"]
    n_reach = variants if vm else variants * seeds
    rows = {
        "world_model": {**wm, "fixed_s": wm_fixed, "seconds": wm_fixed + n_wm * (wm["seconds"] - wm["compile_s"]),
                        "note": f"{seeds} seeds together" if vm else f"{n_wm} run(s), one after another"},
        "uncertainty": {**ens, "fixed_s": ens["compile_s"],
                        "seconds": ens["compile_s"] + seeds * methods * (ens["seconds"] - ens["compile_s"]),
                        "note": f"{seeds * methods} ensembles, one compilation"},
        "reachability": {**dq, "fixed_s": n_reach * dq["compile_s"],
                         "seconds": n_reach * dq["seconds"],
                         "note": f"{variants} variants" + (", seeds together" if vm else f" x {seeds} seeds")},
    }
    if setting is not None and gt is not None:
        failure = "bands" if setting == "ood_only" else "obstacle"
        fr = frame_rate(sizes, failure)
        dr = data_rate(sizes, setting, gt)
        datasets = [dataset_trajectories(sizes, setting)] * seeds if datasets is None else list(datasets)
        shapes = len(set(datasets))
        rows["data"] = {"trains": False, "fixed_s": shapes * dr["compile_s"] + sum(datasets) * dr["trajectory_s"],
                        "note": f"{len(datasets)} dataset(s), {sum(datasets)} trajectories x "
                                f"{1e3 * dr['trajectory_s']:.0f} ms (disk writes not timed)"}
        rows["data"]["seconds"] = rows["data"]["fixed_s"]
        evaluations = seeds * variants if evaluations is None else evaluations
        grid = sizes.eval_xy ** 2 * sizes.eval_theta
        loop = (sizes.rollouts_total + (sizes.rollouts_challenging if challenging else 0)) if rollouts else 0
        frames_loop = loop * (2 + sizes.rollout_steps)
        n_grid = seeds if vm else n_wm   # evaluate(shared=): the grid is encoded once per world model
        frames_pool = 2 * sizes.render_starts * n_reach * (1 if not vm else seeds)
        # every uncertainty stage encodes its dataset (<= 100 frames a trajectory) through the world model
        frames_uq = seeds * methods * int(np.mean(datasets)) * MAX_LEN
        compiles = 1 + (1 + challenging if rollouts else 0) + 2        # grid, closed loops, start pool, encoding
        frames = n_grid * 2 * grid + evaluations * frames_loop + frames_pool + frames_uq
        sec = compiles * fr["compile_s"] + frames * fr["frame_s"]
        rows["evaluation"] = {"trains": False, "fixed_s": sec, "seconds": sec,
                              "note": f"{n_grid} grid encoding(s) of {2 * grid} frames, {evaluations} evaluation(s) "
                                      f"of {frames_loop} closed-loop frames, start pools {frames_pool}, "
                                      f"dataset encoding {frames_uq}: {frames} frames x {1e3 * fr['frame_s']:.2f} ms"}
    rows["total_training" if "data" not in rows else "total"] = {"seconds": sum(r["seconds"] for r in rows.values())}
    return {"device": str(jax.devices()[0]), "rows": rows, "probe_seconds": time.perf_counter() - t0}


def table(est: dict, left_out: str = "data, encoding and evaluation") -> str:
    """The estimate as printed before a run; ``left_out`` names the work the probe did not time."""
    lines = [f"Estimated wall-clock on {est['device']} (probe took {est['probe_seconds']:.0f} s; "
             f"{left_out} not included):"]
    for name, r in est["rows"].items():
        if "steps" in r and r.get("trains", True):
            lines.append(f"  {name:14s} {r['steps']:>7d} steps x {1e3 * r['step_s']:7.1f} ms + compile "
                         f"{r['compile_s']:5.1f} s  = {r['seconds']:7.0f} s  ({r['note']})")
        elif "note" in r:
            lines.append(f"  {name:14s} {'(fixed work)':>52s}= {r['seconds']:7.0f} s  ({r['note']})")
        else:
            lines.append(f"  {name:14s} {'':>52s}= {r['seconds']:7.0f} s")
    return "\n".join(lines)


__all__ = ["estimate", "table", "frame_rate", "data_rate", "dataset_trajectories"]
