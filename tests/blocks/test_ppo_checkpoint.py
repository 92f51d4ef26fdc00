"""PPO checkpoints through brax's own checkpointing: an interrupted run resumes from its latest
checkpoint and trains only the remaining timesteps (a toy vector env: no MJX needed)."""

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from unisafe_jax.envs.blocks import ppo


class Point(Env):
    """x' = x + 0.1 a on a line, reward -x^2: PPO learns to push x to 0."""

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "jax"

    def reset(self, rng):
        x = jax.random.uniform(rng, (), minval=-1.0, maxval=1.0)
        return State(pipeline_state=x, obs=jnp.stack([x, 1.0]), reward=jnp.zeros(()), done=jnp.zeros(()))

    def step(self, state, action):
        x = state.pipeline_state + 0.1 * jnp.clip(action[0], -1, 1)
        return state.replace(pipeline_state=x, obs=jnp.stack([x, 1.0]), reward=-x * x)


CFG = ppo.PPOConfig(num_timesteps=2048, num_envs=8, episode_length=16, batch_size=8, unroll_length=4,
                    num_minibatches=2, num_updates_per_batch=1, num_evals=2, hidden=(8,))


def test_interrupted_ppo_resumes_from_its_checkpoint(tmp_path):
    first = ppo.train_ppo(dataclasses.replace(CFG, num_timesteps=1024), out=tmp_path, env=Point())
    ck, done = ppo.latest_checkpoint(tmp_path)
    assert ck is not None and first["resumed_from"] == 0 and done >= 1024
    logs = []
    second = ppo.train_ppo(CFG, out=tmp_path, env=Point(), log=logs.append)      # the full budget
    assert second["resumed_from"] == done and any("resuming from" in m for m in logs)
    ck2, done2 = ppo.latest_checkpoint(tmp_path)
    assert done2 >= CFG.num_timesteps and ck2 != ck
    # the resumed run started from the checkpoint's parameters, not from a fresh initialisation
    from brax.training.agents.ppo import checkpoint as brax_ckpt
    restored = brax_ckpt.load(str(ck.resolve()))
    fresh = ppo.train_ppo(dataclasses.replace(CFG, num_timesteps=1), env=Point())["params"]
    leaf = lambda p: jax.tree_util.tree_leaves(p[1])[0]
    assert not jnp.allclose(leaf(restored), leaf(fresh))
    # a finished run is not trained again
    again = ppo.train_ppo(CFG, out=tmp_path, env=Point())
    assert again["resumed_from"] == done2 and again["wall_s"] == 0.0


def test_resume_with_another_config_is_refused(tmp_path):
    ppo.train_ppo(dataclasses.replace(CFG, num_timesteps=512), out=tmp_path, env=Point())
    import pytest

    with pytest.raises(ValueError, match=r"differs in \['hidden'\]"):
        ppo.train_ppo(dataclasses.replace(CFG, hidden=(16,)), out=tmp_path, env=Point())


def _tree_bytes(d):
    return {p.relative_to(d): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_truncated_checkpoint_or_config_is_named_and_left_alone(tmp_path):
    """A half-written PPO checkpoint (its tensorstore chunks cut in half) or config.json gets an error
    that names the file, from the loader, from a resume and from load_policy; nothing on disk changes."""
    import pytest

    ppo.train_ppo(dataclasses.replace(CFG, num_timesteps=512), out=tmp_path, env=Point())
    ck, _ = ppo.latest_checkpoint(tmp_path)
    assert len(ppo.load_checkpoint(ck)) >= 2                       # intact: [normalizer, policy, ...]
    for f in (ck / "d").iterdir():                                   # the OCDBT data files
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    before = _tree_bytes(tmp_path)
    with pytest.raises(ValueError, match=r"000000000512: this PPO checkpoint cannot be read .*truncated or corrupted"):
        ppo.load_checkpoint(ck)
    with pytest.raises(ValueError, match=r"this PPO checkpoint cannot be read"):
        ppo.train_ppo(CFG, out=tmp_path, env=Point())                # resuming from it
    assert _tree_bytes(tmp_path) == before
    cfg_file = tmp_path / "config.json"
    cfg_file.write_text(cfg_file.read_text()[:20])
    with pytest.raises(ValueError, match=r"config.json: not valid JSON .*truncated"):
        ppo.load_policy(tmp_path, env=None)
