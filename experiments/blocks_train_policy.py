"""Train a block-plucking task policy: Brax PPO on the dense reward, or BC on safe demonstrations.

    python -m experiments.blocks_train_policy --policy ppo --preset paper --out DIR
    python -m experiments.blocks_train_policy --policy bc --data DATASET/train --preset quick --out DIR

Writes DIR/policy (checkpoint for ``experiments.blocks_dataset --policy-checkpoint DIR/policy``)
and DIR/train_policy.json (config, device, wall-clock, learning curve / losses).
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from unisafe_jax.cli import base_parser, ensure_out_dir, select_preset, with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
from unisafe_jax.io import device_info, write_json

PPO_PRESETS = {"smoke": dict(num_timesteps=2_000, num_envs=8, batch_size=8, num_minibatches=2,
                             num_updates_per_batch=1, unroll_length=5, num_evals=1, episode_length=50),
               "quick": dict(num_timesteps=200_000, num_envs=64, batch_size=64, num_minibatches=4,
                             num_evals=2),
               "paper": dict(num_timesteps=50_000_000, num_envs=2048, num_evals=10)}
EVAL_EPISODES = {"smoke": 4, "quick": 64, "paper": 512}
BC_PRESETS = {"smoke": dict(num_steps=50, batch_size=64), "quick": dict(num_steps=3000),
              "paper": dict(num_steps=50_000)}


@with_devices(setup=configure_mjx_cpu)   # MJX's CPU settings before JAX starts
def main(argv=None):
    p = base_parser(__doc__.splitlines()[1])
    p.add_argument("--policy", choices=("ppo", "bc"), required=True)
    p.add_argument("--setting", choices=("normal", "hard"), default="normal")
    p.add_argument("--data", type=Path, default=None, help="BC: a Trajectories directory (e.g. DATASET/train)")
    p.add_argument("--eval-episodes", type=int, default=None,
                   help="episodes of the trained policy (and of the scripted one, same seeds) to report "
                        "success / failure / incompletion rates (default: preset's; 0: skip)")
    args = p.parse_args(argv)
    if args.eval_episodes is not None and args.eval_episodes < 0:
        p.error(f"--eval-episodes must be >= 0, got {args.eval_episodes}")
    out = ensure_out_dir(args.out, args)
    summary = dict(policy=args.policy, preset=args.preset, device=device_info())
    t0 = time.perf_counter()
    if args.policy == "ppo":
        from unisafe_jax.envs.blocks import ppo
        cfg = ppo.PPOConfig(setting=args.setting, **select_preset(PPO_PRESETS, args.preset))
        res = ppo.train_ppo(cfg, seed=args.seed, log=print, out=out / "policy")
        summary.update(config=cfg, curve=res["metrics"], final_reward=res["final_reward"])
    else:
        from unisafe_jax.data.trajectories import load_trajectories
        from unisafe_jax.envs.blocks import bc
        if args.data is None:
            raise SystemExit("--policy bc needs --data DATASET/train (from experiments.blocks_dataset)")
        traj = load_trajectories(args.data)
        cfg = bc.BCConfig(**select_preset(BC_PRESETS, args.preset))
        params, losses = bc.train_bc(traj, cfg, jax.random.PRNGKey(args.seed))
        bc.save(out / "policy", cfg, params)
        summary.update(config=cfg, loss_first=float(losses[:10].mean()), loss_last=float(losses[-10:].mean()),
                       loss_curve=np.asarray(losses[:: max(1, len(losses) // 100)]))
    summary["wall_s"] = time.perf_counter() - t0
    n_eval = EVAL_EPISODES[args.preset] if args.eval_episodes is None else args.eval_episodes
    if n_eval > 0:
        summary["eval"] = evaluate(args.policy, out / "policy", args.setting, n_eval, args.seed)
        print(f"[blocks_train_policy] {n_eval} episodes: {args.policy} {summary['eval'][args.policy]}, "
              f"scripted {summary['eval']['scripted']}", flush=True)
    write_json(out / "train_policy.json", summary)
    return summary


def evaluate(policy: str, checkpoint: Path, setting: str, episodes: int, seed: int, batch: int = 256) -> dict:
    """Outcome rates of the trained policy and of the scripted one on the same reset keys
    (camera-free env: rates do not depend on rendering)."""
    from unisafe_jax.data.blocks import make_policy, rates
    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig
    from unisafe_jax.envs.blocks.rollout import make_rollout

    env = BlockPluckEnv(BlocksConfig(setting=setting, obs_mode="dict"))
    keys = jax.random.split(jax.random.PRNGKey(10_000 + seed), episodes)
    res = {}
    for name, ckpt in ((policy, checkpoint), ("scripted", None)):
        roll = make_rollout(env, make_policy(name, ckpt, env), obs_keys=("proprio",))
        outcome = np.concatenate([np.asarray(roll(keys[i:i + batch])["outcome"]) for i in range(0, episodes, batch)])
        res[name] = rates(outcome)
    return res


if __name__ == "__main__":
    main()
