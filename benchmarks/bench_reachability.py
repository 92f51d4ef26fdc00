"""Throughput / latency of the reachability stage and the runtime filter (CPU or GPU, JSON out).

    python -m benchmarks.bench_reachability --preset {smoke,quick,paper} --out DIR

Measures (steady state, compilation excluded, ``block_until_ready``):

1. DDQN on the privileged Dubins car (paper solver config): updates/s, imagined transitions/s.
2. Latent imagination with a randomly initialised world model of the preset's size (paper: deter
   512, Gaussian stoch 32, hidden 512, 128x128 RGB image) and a K-member JRD ensemble (paper:
   K = 10, the authors' member MLP): env steps (rollout-steps/s) at several batch sizes.
3. DDQN trained on that latent env (paper solver config): updates/s, imagined transitions/s.
4. The whole filter decision (encoder, posterior step, uncertainty of task and fallback action,
   Q, fallback, HALT) as one jitted call: median latency at batch 1, decisions/s at batch 4096.

Random weights give the same FLOPs as trained ones; values are meaningless, timings are not.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._xla import xla_flops
from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.io import device_info, write_json

SIZES = {
    "smoke": dict(arch="smoke", members=2, ddqn_updates=200, env_batches=(64,), env_steps=10, image=32,
                  filter_batch=64, filter_reps=20, latent_updates=100),
    "quick": dict(arch="quick", members=5, ddqn_updates=2000, env_batches=(256, 1024), env_steps=20, image=64,
                  filter_batch=1024, filter_reps=50, latent_updates=500),
    "paper": dict(arch="paper", members=10, ddqn_updates=5000, env_batches=(256, 1024, 4096), env_steps=20,
                  image=128, filter_batch=4096, filter_reps=200, latent_updates=2000),
}


def _time(fn, *args, reps=1):
    out = jax.block_until_ready(fn(*args))   # compile + warm up
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return np.asarray(ts), out


def bench_ddqn_privileged(n_updates: int) -> dict:
    import dataclasses
    from unisafe_jax.reachability import ddqn, privileged

    env = privileged.dubins_env("obstacle", discrete=True, horizon=20)
    cfg = dataclasses.replace(ddqn.PRESETS["paper"], num_updates=10 * n_updates)
    state = ddqn.ddqn_init(cfg, env, jax.random.PRNGKey(0))
    fn = lambda s: ddqn.ddqn_train_chunk(cfg, env, s, n_updates)
    ts, _ = _time(fn, state, reps=3)
    t = float(np.median(ts))
    return {"updates": n_updates, "seconds": t, "updates_per_second": n_updates / t,
            "imagined_transitions_per_second": n_updates * cfg.num_envs / t, "num_envs": cfg.num_envs,
            "batch_size": cfg.batch_size, "hidden": list(cfg.hidden)}


def make_world(sz: dict):
    from unisafe_jax.uncertainty import EnsembleConfig, init_ensemble
    from unisafe_jax.world_model import feat_dim, init_world_model, world_model_preset

    spec = (("image", (sz["image"], sz["image"], 3), "uint8"),)
    wcfg = world_model_preset(sz["arch"], spec, action_dim=3)
    wparams = init_world_model(wcfg, jax.random.PRNGKey(0))
    ecfg = EnsembleConfig(num_members=sz["members"], d_in=feat_dim(wcfg) + 3, d_out=wcfg.deter)
    eparams = init_ensemble(ecfg, jax.random.PRNGKey(1))
    return wcfg, wparams, ecfg, eparams


def latent_env_for(wcfg, wparams, ecfg, eparams, n_pool=4096):
    from unisafe_jax.reachability.imagination import StartPool, latent_env, uncertainty_apply
    from unisafe_jax.world_model import stoch_dim

    k1, k2 = jax.random.split(jax.random.PRNGKey(2))
    pool = StartPool(stoch=jax.random.normal(k1, (n_pool, stoch_dim(wcfg))),
                     deter=jax.random.normal(k2, (n_pool, wcfg.deter)))
    return latent_env(wparams, wcfg, uncertainty_apply("jrd", ecfg), eparams, pool, epsilon=0.0, kappa=1.0,
                      horizon=20, discrete_actions=jnp.eye(3))


def bench_imagination(env, batches, steps) -> list[dict]:
    out = []
    for b in batches:
        @jax.jit
        def rollout(env, key):
            s = env.reset(key, b)

            def body(s, k):
                a = jax.random.randint(k, (b,), 0, 3)
                s, tr = env.step(s, a, k)
                return s, jnp.mean(tr.margin)
            return jax.lax.scan(body, s, jax.random.split(key, steps))[1]

        ts, _ = _time(rollout, env, jax.random.PRNGKey(0), reps=3)
        t = float(np.median(ts))
        out.append({"batch": b, "steps": steps, "seconds": t, "transitions_per_second": b * steps / t})
    return out


def bench_ddqn_latent(env, n_updates) -> dict:
    import dataclasses
    from unisafe_jax.reachability import ddqn

    cfg = dataclasses.replace(ddqn.PRESETS["paper"], num_updates=10 * n_updates)
    state = ddqn.ddqn_init(cfg, env, jax.random.PRNGKey(0))
    ts, _ = _time(lambda s: ddqn.ddqn_train_chunk(cfg, env, s, n_updates), state, reps=2)
    t = float(np.median(ts))
    return {"updates": n_updates, "seconds": t, "updates_per_second": n_updates / t,
            "imagined_transitions_per_second": n_updates * cfg.num_envs / t, "num_envs": cfg.num_envs}


def bench_filter(wcfg, wparams, ecfg, eparams, batch, reps, dtype: str = "float32") -> dict:
    """Filter decision latency / throughput; ``dtype='bfloat16'`` runs the world model's convs and
    dense layers and the ensemble's matmuls with bf16 operands (f32 accumulation, f32 JRD);
    ``'bfloat16_pad64'`` also uses the ensemble's padded inference form (``fast_inference``)."""
    import dataclasses
    from unisafe_jax.filter import FilterConfig, decide, init_filter_state, world_model_fns
    from unisafe_jax.reachability import ddqn

    if dtype == "bfloat16_pad64":
        from unisafe_jax.uncertainty import fast_inference
        eparams, ecfg = fast_inference(eparams, ecfg, 64)
        dtype = "bfloat16"
    wcfg = dataclasses.replace(wcfg, compute_dtype=dtype)
    ecfg = dataclasses.replace(ecfg, compute_dtype=dtype)
    from unisafe_jax.reachability.imagination import uncertainty_apply
    from unisafe_jax.reachability.networks import QNetwork
    from unisafe_jax.world_model import feat_dim, initial_state

    qcfg = ddqn.PRESETS["paper"]
    qp = QNetwork(hidden=qcfg.hidden, num_actions=3).init(jax.random.PRNGKey(3), jnp.zeros((1, feat_dim(wcfg))))["params"]
    fns = world_model_fns(wcfg, uncertainty_apply("jrd", ecfg), "ddqn", qcfg, discrete_actions=jnp.eye(3))
    cfg = FilterConfig(delta=0.05, epsilon=0.0)
    params = {"wm": wparams, "u": eparams, "q": qp}
    step = jax.jit(lambda p, s, o, a: decide(fns, cfg, p, s, o, a))
    res = {}
    for b, r in ((1, reps), (batch, max(5, reps // 20))):
        size = wcfg.image_size
        obs = {"image": jax.random.randint(jax.random.PRNGKey(4), (b, size, size, 3), 0, 255).astype(jnp.uint8)}
        state = init_filter_state(initial_state(wcfg, (b,)), 3)
        a = jnp.zeros((b,), jnp.int32)
        ts, _ = _time(step, params, state, obs, a, reps=r)
        row = {"batch": b, "median_ms": 1e3 * float(np.median(ts)), "p90_ms": 1e3 * float(np.percentile(ts, 90)),
               "decisions_per_second": b / float(np.median(ts)), "reps": r,
               "flops_per_decision": xla_flops(step, params, state, obs, a) / b}
        # where the time goes: each component alone, jitted the same way
        z = fns.feat(state.latent)
        parts = {"observe": (jax.jit(lambda p, s, o: fns.feat(fns.observe(p, s.latent, s.prev_action, o, s.is_first))),
                             (params, state, obs)),
                 "uncertainty_2_actions": (jax.jit(lambda p, z: fns.uncertainty(p, jnp.concatenate([z, z]),
                                                                                 jnp.zeros((2 * b, 3)))), (params, z)),
                 "q_and_safe_action": (jax.jit(lambda p, z: (fns.q(p, z, jnp.zeros((b,), jnp.int32)),
                                                             fns.safe_action(p, z))), (params, z))}
        for name, (fn, args) in parts.items():
            t_part, _ = _time(fn, *args, reps=r)
            row[f"{name}_median_ms"] = 1e3 * float(np.median(t_part))
            row[f"{name}_flops"] = xla_flops(fn, *args) / b
        res[f"batch_{b}"] = row
    return res


@with_devices
def main(argv=None) -> dict:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--skip", nargs="*", default=[], choices=["ddqn", "imagination", "latent_ddqn", "filter"])
    p.add_argument("--filter-dtypes", nargs="+", default=["float32"], choices=["float32", "bfloat16", "bfloat16_pad64"])
    args = p.parse_args(argv)
    out = ensure_out_dir(args.out, args, on_change="history")
    sz = select_preset(SIZES, args.preset)
    res = {"preset": args.preset, "sizes": sz, "device": device_info()}
    if "ddqn" not in args.skip:
        res["ddqn_privileged"] = bench_ddqn_privileged(sz["ddqn_updates"])
        print("ddqn_privileged", res["ddqn_privileged"], flush=True)
        write_json(out / "bench_reachability.json", res)
    wcfg, wparams, ecfg, eparams = make_world(sz)
    res["world_model"] = {"deter": wcfg.deter, "stoch": wcfg.stoch, "hidden": wcfg.hidden, "image": wcfg.image_size,
                          "ensemble_members": ecfg.num_members, "ensemble_flops_per_query": ecfg.flops_per_query()}
    env = latent_env_for(wcfg, wparams, ecfg, eparams)
    if "imagination" not in args.skip:
        res["imagination"] = bench_imagination(env, sz["env_batches"], sz["env_steps"])
        print("imagination", res["imagination"])
    if "latent_ddqn" not in args.skip:
        res["ddqn_latent"] = bench_ddqn_latent(env, sz["latent_updates"])
        print("ddqn_latent", res["ddqn_latent"])
    if "filter" not in args.skip:
        for dt in args.filter_dtypes:
            key = "filter" if dt == "float32" else f"filter_{dt}"
            res[key] = bench_filter(wcfg, wparams, ecfg, eparams, sz["filter_batch"], sz["filter_reps"], dt)
            print(key, res[key], flush=True)
            write_json(out / "bench_reachability.json", res)
    write_json(out / "bench_reachability.json", res)
    return res


if __name__ == "__main__":
    main()
