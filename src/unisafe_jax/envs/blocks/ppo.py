"""Brax PPO on the block-plucking dense reward from state observations.

``train_ppo(PPOConfig(...), seed) -> dict(params, metrics, final_reward, wall_s)`` runs
``brax.training.agents.ppo.train`` on ``BlockPluckEnv`` (vector obs, episode end at failure or
success, Brax's vmap / episode / auto-reset wrappers). With ``out`` the run checkpoints through
brax's own PPO checkpointing (``save_checkpoint_path``, one orbax checkpoint per evaluation under
``out/checkpoints/from_<step>/<step>``) next to its JSON config, and a rerun with the same ``out``
resumes: it restores the latest checkpoint (``restore_checkpoint_path``: normalizer, policy and
value parameters) and trains the remaining timesteps (brax restores parameters only, so the Adam
moments restart). ``load_policy`` returns a rollout policy (``init`` / ``act``, deterministic mean
action) for ``rollout.make_rollout`` from the latest checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Callable, Optional

import jax
import jax.numpy as jnp

from unisafe_jax.envs.blocks import task
from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig
from unisafe_jax.config_io import config_from_dict
from unisafe_jax.io import read_json, write_json


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    setting: str = "normal"
    num_timesteps: int = 20_000_000
    num_envs: int = 2048
    episode_length: int = 300
    batch_size: int = 512
    unroll_length: int = 10
    num_minibatches: int = 32
    num_updates_per_batch: int = 8
    discounting: float = 0.97
    learning_rate: float = 1e-3
    entropy_cost: float = 1e-2
    reward_scaling: float = 0.1
    num_evals: int = 5
    hidden: tuple = (256, 256, 256)
    w_reach: float = 2.0   # shaping towards c2's grasp point (0 = the paper's terms only)


def make_env(cfg: PPOConfig) -> BlockPluckEnv:
    return BlockPluckEnv(BlocksConfig(setting=cfg.setting, obs_mode="vector", post_failure_steps=0,
                                      max_steps=cfg.episode_length,
                                      task=task.TaskConfig(w_reach=cfg.w_reach)))


def _network_factory(cfg: PPOConfig):
    from brax.training.agents.ppo import networks as ppo_networks
    return functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=cfg.hidden,
                             value_hidden_layer_sizes=cfg.hidden)


def _brax_jax_compat() -> None:
    """brax 0.14.2's PPO calls ``jax.device_put_replicated``, which jax >= 0.10 removed (it raises
    AttributeError). Install the documented drop-in (stack a leading device axis) if missing."""
    try:
        jax.device_put_replicated  # noqa: B018
    except AttributeError:
        def device_put_replicated(x, devices):
            return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices))), x)
        jax.device_put_replicated = device_put_replicated


def latest_checkpoint(out: Path) -> tuple[Path | None, int]:
    """(directory, environment step) of the newest PPO checkpoint under ``out/checkpoints`` (None, 0 if none).
    Each (re)started run writes ``from_<s>/<k>``: ``k`` steps after resuming at step ``s``."""
    best, best_step = None, 0
    root = Path(out) / "checkpoints"
    for seg in root.glob("from_*") if root.is_dir() else ():
        if not seg.name[5:].isdigit():
            continue
        for ck in seg.iterdir():
            if ck.is_dir() and ck.name.isdigit() and (ck / "ppo_network_config.json").exists():
                step = int(seg.name[5:]) + int(ck.name)
                if step >= best_step:
                    best, best_step = ck, step
    return best, best_step


def load_checkpoint(ck: Path):
    """brax's PPO checkpoint loader (``[normalizer, policy, value]`` parameters) with an error that names
    a checkpoint it cannot read (truncated or corrupted files raise from tensorstore / JSON deep inside
    orbax); nothing on disk is changed."""
    from brax.training.agents.ppo import checkpoint as brax_ckpt

    try:
        return brax_ckpt.load(str(Path(ck).resolve()))
    except Exception as e:  # orbax / tensorstore / json raise many types; name the file instead
        msg = " ".join(str(e).split())[:240]
        raise ValueError(f"{ck}: this PPO checkpoint cannot be read ({type(e).__name__}: {msg}); it may be "
                         "truncated or corrupted. Delete that directory to resume from the checkpoint before it, "
                         "or use a fresh output directory") from e


def train_ppo(cfg: PPOConfig = PPOConfig(), seed: int = 0, log: Callable = lambda *a: None,
              out: Optional[Path] = None, env=None) -> dict:
    """Train (resuming from ``out``'s latest checkpoint, if any) and checkpoint into ``out``; returns
    params, eval metrics, wall-clock and ``resumed_from`` (environment steps already done).
    ``env``: any vector-observation brax Env (default: the block task of ``cfg``)."""
    from brax.training.agents.ppo import train as ppo_train
    _brax_jax_compat()
    env = make_env(cfg) if env is None else env
    restore, done = (None, 0)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        restore, done = latest_checkpoint(out)
        if restore is not None and (out / "config.json").exists():
            old = read_json(out / "config.json")
            new = json.loads(json.dumps(dataclasses.asdict(cfg)))
            diff = sorted(k for k in new if k != "num_timesteps" and old.get(k) != new[k])
            if diff:
                raise ValueError(f"{out}: its checkpoints were trained with another PPO config (differs in {diff}); "
                                 f"use a new output directory")
        restored = None if restore is None else load_checkpoint(restore)   # a clear error, before any write
        write_json(out / "config.json", cfg)
        if restore is not None:
            log(f"[ppo] resuming from {restore} ({done} of {cfg.num_timesteps} environment steps done)")
            if done >= cfg.num_timesteps:
                return dict(params=restored, metrics=[], final_reward=None, wall_s=0.0, resumed_from=done)
    history = []
    t0 = time.perf_counter()

    def progress(step, metrics):
        wall = time.perf_counter() - t0
        row = {"step": int(step) + done, "wall_s": wall,
               **{k: float(v) for k, v in metrics.items() if jnp.ndim(v) == 0}}
        if history:  # env steps per second of training + evaluation since the previous report
            row["env_steps_per_s"] = (row["step"] - history[-1]["step"]) / max(wall - history[-1]["wall_s"], 1e-9)
        history.append(row)
        rate = f", {row['env_steps_per_s']:,.0f} env steps/s" if "env_steps_per_s" in row else " (incl. compile)"
        log(f"[ppo] step {int(step) + done}: eval reward {row.get('eval/episode_reward', float('nan')):.2f} "
            f"at {wall:.1f} s{rate}")

    make_policy, params, _ = ppo_train.train(
        environment=env, num_timesteps=cfg.num_timesteps - done, num_envs=cfg.num_envs,
        episode_length=cfg.episode_length, batch_size=cfg.batch_size, unroll_length=cfg.unroll_length,
        num_minibatches=cfg.num_minibatches, num_updates_per_batch=cfg.num_updates_per_batch,
        discounting=cfg.discounting, learning_rate=cfg.learning_rate, entropy_cost=cfg.entropy_cost,
        reward_scaling=cfg.reward_scaling, normalize_observations=True, num_evals=cfg.num_evals,
        num_eval_envs=min(128, cfg.num_envs), network_factory=_network_factory(cfg), seed=seed + done,
        progress_fn=progress,
        save_checkpoint_path=None if out is None else str((out / "checkpoints" / f"from_{done}").resolve()),
        restore_checkpoint_path=None if restore is None else str(restore.resolve()))
    wall = time.perf_counter() - t0
    final = history[-1].get("eval/episode_reward") if history else None
    return dict(params=params, metrics=history, final_reward=final, wall_s=wall, resumed_from=done)


def _networks(cfg: PPOConfig):
    """The PPO networks of ``cfg`` for the block task (parameters come from a checkpoint)."""
    from brax.training.acme import running_statistics
    env = make_env(cfg)
    return _network_factory(cfg)(env.observation_size, env.action_size,
                                 preprocess_observations_fn=running_statistics.normalize)


def load_policy(path: Path, env: BlockPluckEnv):
    """Rollout policy from a saved PPO run (reads ``obs["state"]`` of a dict-obs env)."""
    from brax.training.agents.ppo import networks as ppo_networks
    path = Path(path)
    cfg = config_from_dict(PPOConfig, read_json(path / "config.json"), source=path / "config.json")
    nets = _networks(cfg)
    ck, _ = latest_checkpoint(path)
    if ck is None:
        raise FileNotFoundError(f"{path}: no PPO checkpoint under {path / 'checkpoints'}")
    params = load_checkpoint(ck)
    inference = ppo_networks.make_inference_fn(nets)(params[:2], deterministic=True)
    return _BrainPolicy(inference)


@dataclasses.dataclass(frozen=True)
class _BrainPolicy:
    inference: Callable

    def init(self, key, state):
        return dict(key=key)

    def act(self, carry, state):
        key, sub = jax.random.split(carry["key"])
        action, _ = self.inference(state.obs["state"], sub)
        return dict(key=key), action
