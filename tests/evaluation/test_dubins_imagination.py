"""The imagination probes against closed forms: an oracle 'world model' whose prior is the true
Dubins dynamics must score a perfect action response and zero car error; a mirrored oracle (left and
right swapped) must score sign accuracy 0; a frozen one the standing-still baseline."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.envs import dubins
from unisafe_jax.evaluation import dubins_imagination as DI
from unisafe_jax.world_model import world_model_preset
from unisafe_jax.world_model.rssm import RSSMState


def _pose(states):
    s = jnp.asarray(states)
    return jnp.concatenate([s[..., :2], jnp.cos(s[..., 2:3]), jnp.sin(s[..., 2:3])], -1)


def _state(stoch):
    z = jnp.zeros(stoch.shape[:-1] + (0,))
    return RSSMState(deter=stoch, stoch=stoch, mean=z, std=z, logits=z)


def _oracle(monkeypatch, mode="true"):
    """observe -> the true state as latent; imagine -> the true dynamics (or mirrored / frozen);
    decode -> the pose vector of the latent state. (The probes' jitted chunks are traced anew.)"""
    jax.clear_caches()
    def observe(params, config, obs, action, is_first, key, sample=True):
        p = obs[DI.POSE_KEY]
        th = jnp.arctan2(p[..., 3], p[..., 2])
        s = jnp.concatenate([p[..., :2], th[..., None]], -1)
        return _state(s), _state(s)

    def imagine(params, config, start, key, actions=None, sample=True):
        idx = jnp.argmax(actions, -1).astype(jnp.int32)
        if mode == "mirror":
            idx = 2 - idx
        if mode == "frozen":
            out = jnp.broadcast_to(start.stoch[:, None], idx.shape + (3,))
            return _state(out), actions

        def body(s, a):
            s = dubins.step_discrete(s, a)
            return s, s
        _, traj = jax.lax.scan(body, start.stoch, jnp.swapaxes(idx, 0, 1))
        return _state(jnp.swapaxes(traj, 0, 1)), actions

    monkeypatch.setattr(DI, "observe", observe)
    monkeypatch.setattr(DI, "imagine", imagine)
    monkeypatch.setattr(DI, "decode", lambda params, config, feat: {DI.POSE_KEY: _pose(feat[..., :3])})
    monkeypatch.setattr(DI, "get_feat", lambda s: s.stoch)


def _dataset(n=6, t_len=30, seed=0):
    rng = np.random.default_rng(seed)
    s0 = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), rng.uniform(0, 2 * np.pi, n)], -1)
    acts = rng.integers(0, 3, (n, t_len))
    states = [s0.astype(np.float32)]
    for t in range(t_len - 1):
        states.append(np.asarray(dubins.step_discrete(jnp.asarray(states[-1]), jnp.asarray(acts[:, t], jnp.int32))))
    states = np.stack(states, 1).astype(np.float32)
    return Trajectories(obs={DI.POSE_KEY: np.asarray(_pose(states), np.float32)},
                        action=np.eye(3, dtype=np.float32)[acts], label=np.ones((n, t_len), np.int8),
                        state=states, is_first=np.broadcast_to(np.arange(t_len) == 0, (n, t_len)).copy(),
                        is_last=np.broadcast_to(np.arange(t_len) == t_len - 1, (n, t_len)).copy(),
                        length=np.full(n, t_len, np.int32), meta={"env": "dubins"})


CFG = world_model_preset("smoke", ((DI.POSE_KEY, (4,), "float32"),), 3)


def _closed_form_separation(h, v=1.0, dt=0.05, omega=1.25):
    """Left minus right sideways offset after h steps: 2 v dt sum_{k<h} sin(k omega dt)."""
    return 2 * v * dt * sum(math.sin(k * omega * dt) for k in range(h))


def test_action_response_of_the_true_dynamics_is_perfect(monkeypatch):
    _oracle(monkeypatch)
    out = DI.action_response(None, CFG, _dataset(), jax.random.PRNGKey(0), context=5, horizon=10, steps=(5, 10))
    assert out["steps"] == [5, 10] and out["count"] == 6
    for j, h in enumerate((5, 10)):
        assert out["true_separation_m"][j] == pytest.approx(_closed_form_separation(h), abs=1e-5)
        assert out["separation_m"][j] == pytest.approx(out["true_separation_m"][j], abs=1e-5)
        assert out["true_forward_m"][j] == pytest.approx(0.05 * h, abs=1e-5)   # straight on: v dt per step
    assert out["sign_accuracy"] == [1.0, 1.0] and out["ratio"] == pytest.approx([1.0, 1.0])
    assert out["vanished"] == [0.0, 0.0]


def test_action_response_sees_swapped_and_missing_action_effects(monkeypatch):
    _oracle(monkeypatch, "mirror")
    out = DI.action_response(None, CFG, _dataset(), jax.random.PRNGKey(0), context=5, horizon=10)
    assert out["sign_accuracy"] == [0.0, 0.0] and out["ratio"] == pytest.approx([-1.0, -1.0])
    _oracle(monkeypatch, "frozen")
    out = DI.action_response(None, CFG, _dataset(), jax.random.PRNGKey(0), context=5, horizon=10)
    assert out["sign_accuracy"] == [0.0, 0.0] and out["separation_m"] == pytest.approx([0.0, 0.0])
    assert out["forward_m"] == pytest.approx([0.0, 0.0])


def test_car_error_is_zero_for_the_true_dynamics_and_the_baseline_for_a_frozen_car(monkeypatch):
    traj = _dataset()
    _oracle(monkeypatch)
    out = DI.imagined_car_error(None, CFG, traj, jax.random.PRNGKey(0), context=5, horizon=20, steps=(1, 10, 20))
    assert out["steps"] == [1, 10, 20] and out["count"] == [6, 6, 6]
    np.testing.assert_allclose(out["error_m"], 0.0, atol=1e-5)
    assert out["vanished"] == [0.0, 0.0, 0.0]
    # a car standing still is as far off as the car travelled (chord of the true path since the context)
    s = traj.state
    expect = [np.mean(np.linalg.norm(s[:, 5 + k, :2] - s[:, 5, :2], axis=-1)) for k in (1, 10, 20)]
    np.testing.assert_allclose(out["still_m"], expect, atol=1e-5)
    _oracle(monkeypatch, "frozen")
    out = DI.imagined_car_error(None, CFG, traj, jax.random.PRNGKey(0), context=5, horizon=20, steps=(1, 10, 20))
    np.testing.assert_allclose(out["error_m"], out["still_m"], atol=1e-5)


def test_action_response_refuses_steps_beyond_the_horizon():
    with pytest.raises(ValueError, match="horizon"):
        DI.action_response(None, CFG, _dataset(), jax.random.PRNGKey(0), horizon=5, steps=(10,))


def _oracle_encoder(monkeypatch, feat_of_state):
    """encode_trajectories -> feat = feat_of_state(the trajectory's true states)."""
    monkeypatch.setattr(DI, "encode_trajectories",
                        lambda params, config, traj, batch_size, key, sample=False: {"feat": feat_of_state(traj.state)})


def test_pose_probe_recovers_a_latent_that_is_the_pose_and_not_noise(monkeypatch):
    """The ridge probe against its limits: a latent that is the state gives (x, y) exactly
    (R^2 = 1) and (cos, sin) only in part; a latent that is (x, y, cos, sin) gives every column
    exactly; a latent of pure noise scores R^2 <= ~0 on the held-out trajectories."""
    traj = _dataset(n=40, t_len=20, seed=3)
    _oracle_encoder(monkeypatch, lambda s: np.asarray(s))
    out = DI.latent_pose_probe(None, CFG, traj, jax.random.PRNGKey(0), ridge=1e-6)
    fit_on = DI.latent_pose_probe(None, CFG, traj.select(np.arange(20, 40)), jax.random.PRNGKey(0), ridge=1e-6,
                                  fit_traj=traj.select(np.arange(20)))
    assert fit_on == out                                        # fit_traj = the first half: the same split
    assert out["r2"]["x"] == pytest.approx(1.0, abs=1e-6) and out["r2"]["y"] == pytest.approx(1.0, abs=1e-6)
    assert 0.0 < out["heading_r2"] < 0.99
    assert out["fit_steps"] == 20 * 20 and out["score_steps"] == 20 * 20
    _oracle_encoder(monkeypatch, lambda s: np.asarray(_pose(s)))
    out = DI.latent_pose_probe(None, CFG, traj, jax.random.PRNGKey(0), ridge=1e-6)
    np.testing.assert_allclose(list(out["r2"].values()), 1.0, atol=1e-6)
    rngs = iter(np.random.default_rng(k) for k in (7, 8))            # fit half, then scored half
    _oracle_encoder(monkeypatch, lambda s: next(rngs).normal(size=s.shape[:2] + (8,)))
    out = DI.latent_pose_probe(None, CFG, traj, jax.random.PRNGKey(0))
    assert max(out["r2"].values()) < 0.1


def test_pose_probe_refuses_bad_arguments():
    import dataclasses

    with pytest.raises(ValueError, match="fit_fraction"):
        DI.latent_pose_probe(None, CFG, _dataset(), jax.random.PRNGKey(0), fit_fraction=1.0)
    with pytest.raises(ValueError, match="2 trajectories"):
        DI.latent_pose_probe(None, CFG, _dataset(n=1), jax.random.PRNGKey(0))
    traj = _dataset()
    wide = dataclasses.replace(traj, state=np.zeros(traj.state.shape[:2] + (21,), np.float32))   # a block state
    with pytest.raises(ValueError, match=r"Dubins state \(N, T, 3\)"):
        DI.latent_pose_probe(None, CFG, wide, jax.random.PRNGKey(0))
