"""unisafe_jax.data.blocks on a fake batched rollout (no simulator): which trajectories ``collect``
keeps, trimming, the give-up rule, outcome rates and the policy-name errors."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from unisafe_jax.data.blocks import collect, make_policy, rates

T = 12


def fake_rollout(log):
    """rollout(keys (B, 2)) -> the dict a block rollout returns; outcome and length drawn from the
    keys (so the same key gives the same batch), ``ee_pose[..., 0]`` = the global rollout number."""
    def roll(keys):
        keys = np.asarray(keys)                                         # (B, 2) uint32 raw keys
        b = keys.shape[0]
        first = sum(len(x) for x in log)
        ids = np.arange(first, first + b)
        log.append(ids)
        outcome = (keys[:, 1].astype(np.int64) % 3) - 1                 # in {-1, 0, 1}
        length = 3 + (keys[:, 1].astype(np.int64) % (T - 3))
        pose = np.zeros((b, T, 7), np.float32)
        pose[..., 0] = ids[:, None]
        label = np.where((outcome[:, None] == -1) & (np.arange(T)[None] == length[:, None] - 1), -1, 1)
        return {"outcome": outcome, "length": length.astype(np.int32), "label": label.astype(np.int8),
                "obs": {"ee_pose": pose}, "action": np.ones((b, T, 7), np.float32),
                "state": np.zeros((b, T, 21), np.float32), "reward": np.ones((b, T), np.float32)}
    return roll


def _reference(key, num, batch, successes_only, max_batches):
    """The batches ``collect`` should draw, replayed by hand: (kept rollout ids, kept outcomes, all outcomes)."""
    log = []
    roll = fake_rollout(log)
    kept, kept_out, all_out = [], [], []
    for _ in range(max_batches):
        if len(kept) >= num:
            break
        key, sub = jax.random.split(key)
        out = roll(jax.random.split(sub, batch))
        all_out += list(out["outcome"])
        for i in range(batch):
            if len(kept) < num and (not successes_only or out["outcome"][i] == 1):
                kept.append(int(out["obs"]["ee_pose"][i, 0, 0]))
                kept_out.append(int(out["outcome"][i]))
    return kept, kept_out, all_out, log


@pytest.mark.parametrize("successes_only", [False, True])
def test_collect_keeps_what_a_hand_replay_keeps(successes_only):
    key = jax.random.PRNGKey(3)
    num, batch = 7, 4
    traj, kept_outcome, all_outcome = collect(fake_rollout([]), key, num, batch, successes_only=successes_only)
    ids, ref_kept, ref_all, _ = _reference(key, num, batch, successes_only, max(5, 10 * -(-num // batch)))
    assert traj.num == num == len(ids)
    np.testing.assert_array_equal(traj.obs["ee_pose"][:, 0, 0].astype(int), ids)
    np.testing.assert_array_equal(kept_outcome, ref_kept)
    np.testing.assert_array_equal(all_outcome, ref_all)
    if successes_only:
        assert (kept_outcome == 1).all()
    # trimmed to the longest kept trajectory, padding zeroed
    assert traj.max_len == int(traj.length.max()) <= T
    assert (traj.action[np.arange(traj.max_len)[None] >= traj.length[:, None]] == 0).all()


def test_collect_stops_after_max_batches_with_what_it_has(capsys):
    log = []
    never = lambda keys: {**fake_rollout(log)(keys), "outcome": np.zeros(keys.shape[0], np.int64)}
    traj, kept, every = collect(never, jax.random.PRNGKey(0), 3, 2, successes_only=True, max_batches=4)
    assert traj is None and kept.shape == (0,) and every.shape == (8,) and len(log) == 4
    assert "only 0/3 trajectories after 4 batches" in capsys.readouterr().out


def test_rates_against_counts():
    r = rates(np.array([1, 1, -1, 0, 1]))
    assert r == {"n": 5, "success": 0.6, "failure": 0.2, "incompletion": 0.2}
    assert rates(np.zeros(0))["n"] == 0 and rates(np.zeros(0))["success"] == 0.0


def test_make_policy_names_the_problem():
    class Env:
        class cfg:
            ctrl_dt = 0.1
    with pytest.raises(ValueError, match="--policy ppo needs --policy-checkpoint"):
        make_policy("ppo", None, Env())
    with pytest.raises(ValueError, match="unknown policy 'mpc'"):
        make_policy("mpc", "somewhere", Env())
    assert make_policy("scripted", None, Env()).dt == 0.1
