"""What the safety filter costs in the block task's closed loop: env steps/s with and without it.

    python -m benchmarks.bench_blocks_filter --preset paper --out DIR      # GPU: 1000 envs, 128² cameras

For each batch size it times (after compilation, best of ``repeats``) the jitted closed loop of
:func:`unisafe_jax.evaluation.blocks.make_closed_loop` over ``steps`` control steps, the scripted
task policy proposing actions:
  unfiltered  env step with both cameras rendered (the task policy alone)
  filtered    the same plus the filter's decision every step: world-model posterior from both
              cameras and the pose, the K-member ensemble's uncertainty (log |JRD|) of the task and
              fallback actions, SAC's Q and fallback action
and reports env steps/s (= envs × steps / seconds) and the ratio (the issue's goal: ≤ 2×). The
filter's networks are freshly initialised at the preset's sizes (``blocks`` world model for
``paper``): speed does not depend on training. Writes DIR/bench_blocks_filter.json.
On a CPU, ``PJRT_NPROC=1`` and the XLA fusion flag are set at start (``envs.blocks.cpu``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.io import device_info, write_json


@dataclasses.dataclass(frozen=True)
class Preset:
    batches: tuple
    steps: int
    repeats: int
    image_size: int
    wm_preset: str
    members: int = 5


PRESETS = {
    "smoke": Preset(batches=(2,), steps=3, repeats=1, image_size=64, wm_preset="smoke", members=2),
    "quick": Preset(batches=(16,), steps=10, repeats=1, image_size=64, wm_preset="quick"),
    "paper": Preset(batches=(1000,), steps=50, repeats=2, image_size=128, wm_preset="blocks"),
}


def random_filter(wm_preset: str, image_size: int, members: int, key):
    """(FilterFns, FilterConfig, params, latent0) of an untrained filter at these sizes."""
    from unisafe_jax.filter import FilterConfig, world_model_fns
    from unisafe_jax.reachability import sac
    from unisafe_jax.reachability.api import _ActionSpace
    from unisafe_jax.uncertainty import uncertainty_pure
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig, init_ensemble
    from unisafe_jax.world_model import (
        feat_dim,
        init_world_model,
        initial_state,
        world_model_preset,
    )

    s = (image_size, image_size, 3)
    spec = (("front", s, "uint8"), ("wrist", s, "uint8"), ("ee_pose", (7,), "float32"))
    wcfg = world_model_preset(wm_preset, spec, 7)
    k_w, k_u, k_a, k_c = jax.random.split(key, 4)
    ecfg = EnsembleConfig(num_members=members, d_in=feat_dim(wcfg) + 7, d_out=wcfg.deter)
    sc = dataclasses.replace(sac.PRESETS["quick" if wm_preset != "blocks" else "paper"])
    space = _ActionSpace(7)
    f0, a0 = jnp.zeros((1, feat_dim(wcfg))), jnp.zeros((1, 7))
    actor = sac._actor(sc, space).init(k_a, f0)["params"]
    critic = jax.vmap(lambda k: sac._critic(sc).init(k, f0, a0)["params"])(jax.random.split(k_c, 2))
    fns = world_model_fns(wcfg, uncertainty_pure("jrd_abs", ecfg), "sac", sc, env=space, halt_hold_dims=(6,))
    params = {"wm": init_world_model(wcfg, k_w), "u": init_ensemble(ecfg, k_u), "q": {"actor": actor, "critic": critic}}
    return fns, FilterConfig(delta=0.1, epsilon=1e9), params, initial_state(wcfg, (1,))


def run(preset: Preset, key=None) -> dict:
    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig
    from unisafe_jax.envs.blocks.policies import ScriptedPolicy
    from benchmarks.bench_blocks_env import _time
    from unisafe_jax.evaluation.blocks import make_closed_loop

    key = jax.random.PRNGKey(0) if key is None else key
    env = BlockPluckEnv(BlocksConfig(obs_mode="dict", image_size=preset.image_size, max_steps=preset.steps))
    policy = ScriptedPolicy(dt=env.cfg.ctrl_dt)
    fns, cfg, params, latent0 = random_filter(preset.wm_preset, preset.image_size, preset.members, key)
    rows = []
    for n in preset.batches:
        keys = jax.random.split(jax.random.fold_in(key, n), n)
        plain = make_closed_loop(env, policy, None, None, preset.steps)
        filt = make_closed_loop(env, policy, fns, cfg, preset.steps, latent0=latent0)
        t_plain, c_plain = _time(plain, {}, keys, repeats=preset.repeats)
        t_filt, c_filt = _time(filt, params, keys, repeats=preset.repeats)
        row = {"envs": n, "steps": preset.steps,
               "unfiltered_steps_per_s": n * preset.steps / t_plain, "filtered_steps_per_s": n * preset.steps / t_filt,
               "filter_cost_ratio": t_filt / t_plain, "compile_s": {"unfiltered": c_plain, "filtered": c_filt}}
        print(f"[bench_blocks_filter] {n} envs: unfiltered {row['unfiltered_steps_per_s']:.0f} steps/s, filtered "
              f"{row['filtered_steps_per_s']:.0f} steps/s, ratio {row['filter_cost_ratio']:.2f}", flush=True)
        rows.append(row)
    return {"preset": dataclasses.asdict(preset), "rows": rows, "device": device_info()}


@with_devices(setup=configure_mjx_cpu)   # MJX's CPU settings before JAX starts
def main(argv=None):
    p = base_parser(__doc__.splitlines()[0])
    args = p.parse_args(argv)
    preset = select_preset(PRESETS, args.preset)
    out = ensure_out_dir(args.out, args, on_change="history")
    res = run(preset, jax.random.PRNGKey(args.seed))
    write_json(out / "bench_blocks_filter.json", res)
    return res


if __name__ == "__main__":
    main()
