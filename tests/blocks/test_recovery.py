"""evaluation.recovery and experiments.block_recovery: the interventions' actions against closed forms,
the plain episodes against the scripted policy's own rollout (an MJX module: it runs in the suite's MJX part)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.envs.blocks import policies as P
from unisafe_jax.evaluation import recovery as R

DT, POS, ROT = 0.05, 0.05, 0.15


def _params(speed=0.2, yaw=0.1, pitch=0.1):
    return dict(pull_speed=jnp.float32(speed), yaw=jnp.float32(yaw), pitch=jnp.float32(pitch),
                dx=jnp.float32(0.0), dy=jnp.float32(0.0), dz=jnp.float32(0.0))


def _direction(p):
    return np.array([-np.cos(p["pitch"]) * np.cos(p["yaw"]), np.cos(p["pitch"]) * np.sin(p["yaw"]), np.sin(p["pitch"])])


@pytest.mark.parametrize("mode", [0, 1, 2])
def test_before_the_switch_the_action_is_the_scripted_one_after_it_bounded_with_the_tasks_gripper(mode):
    r = P.ScriptedRanges()
    params, carry = _params(), dict(grasp=jnp.array([0.4, 0.0, 0.1]))
    rng = np.random.default_rng(mode)
    for t in (10, 50, 57, 59, 60, 70, 90):
        proprio = jnp.asarray(np.concatenate([[0.4, 0.0, 0.1] + rng.normal(0, 0.03, 3), [0, 0, 1, 0],
                                              rng.uniform(0, 0.04, 1)]), jnp.float32)
        a_task = np.asarray(P.act(params, carry, proprio, t, DT, r, pos_scale=POS, rot_scale=ROT))
        a = np.asarray(R.switched_action(params, carry, proprio, t, DT, r, mode, 59, 0.5, POS, ROT))
        if t < 59:
            np.testing.assert_array_equal(a, a_task)
        else:
            assert np.all(np.abs(a[:6]) <= 0.5 + 1e-7)
            assert a[6] == a_task[6]


def test_on_its_waypoint_hold_stands_still_fast_pulls_at_the_bound_and_back_at_the_pulls_speed():
    r = P.ScriptedRanges()
    params, grasp = _params(speed=0.2), np.array([0.4, 0.0, 0.1])
    carry, d = dict(grasp=jnp.asarray(grasp)), _direction(_params(speed=0.2))
    t_s, t = 60, 63
    pulled_s = 0.2 * (t_s - r.t_pull) * DT                       # 0.05 m pulled when the fallback takes over
    ee_on = {1: grasp + d * pulled_s,                               # hold: the waypoint stays at pulled_s
             0: grasp + d * (pulled_s + 0.5 * POS / DT * (t - t_s) * DT),   # fast: 0.5 m/s from there
             2: grasp + d * (pulled_s - 0.2 * (t - t_s) * DT)}      # back: the pull's 0.2 m/s backwards
    want = {1: np.zeros(3), 0: 0.5 * d, 2: -0.2 * DT / POS * d}
    for mode, ee in ee_on.items():
        proprio = jnp.asarray(np.concatenate([ee, [0, 0, 1, 0], [0.02]]), jnp.float32)
        a = np.asarray(R.switched_action(params, carry, proprio, t, DT, r, mode, t_s, 0.5, POS, ROT))
        np.testing.assert_allclose(a[:3], want[mode], atol=1e-5)


def test_bad_arguments_are_refused():
    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig

    env = BlockPluckEnv(BlocksConfig(obs_mode="dict", max_steps=10))
    with pytest.raises(ValueError, match="unknown interventions"):
        R.recovery_outcomes(env, jax.random.split(jax.random.PRNGKey(0), 2), (5,), modes=("jump",))
    with pytest.raises(ValueError, match="switch_steps"):
        R.recovery_outcomes(env, jax.random.split(jax.random.PRNGKey(0), 2), ())
    with pytest.raises(ValueError, match="leads"):
        R.saved_by_lead(env, jax.random.split(jax.random.PRNGKey(0), 2), (0,))
    with pytest.raises(ValueError, match="bound"):
        R.make_recovery_rollout(env, bound=1.5)
    with pytest.raises(ValueError, match="obs_mode"):
        R.make_recovery_rollout(BlockPluckEnv(BlocksConfig(max_steps=10)))


def test_smoke_run_plays_the_scripted_episodes_and_a_hold_before_the_pull_never_succeeds(tmp_path):
    from experiments import block_recovery
    from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig
    from unisafe_jax.envs.blocks.rollout import make_rollout

    out = tmp_path / "rec"
    res = block_recovery.main(["--preset", "smoke", "--out", str(out)])
    for f in ("recovery.json", "recovery.md", "recovery.png"):
        assert (out / f).stat().st_size > 0
    saved = json.loads((out / "recovery.json").read_text())
    episodes, steps, switch, leads = block_recovery.PRESETS["smoke"]
    assert saved["episodes"] == episodes and [r["t_switch"] for r in saved["rows"]][::3] == list(switch)
    # The plain episodes are the scripted policy's, step for step: the rollout the datasets use, same keys.
    env = BlockPluckEnv(BlocksConfig(obs_mode="dict", max_steps=steps))
    keys = jax.random.split(jax.random.PRNGKey(0), episodes)
    ref = make_rollout(env, P.ScriptedPolicy(dt=env.cfg.ctrl_dt), obs_keys=("proprio",))(keys)
    base = np.asarray(res["outcomes"]["baseline"])
    np.testing.assert_array_equal(base, np.asarray(ref["outcome"]))
    assert len(set(base.tolist())) > 1, "the smoke episodes should not all end alike"
    label = np.asarray(ref["label"])
    first_fail = [int(np.argmax(l < 0)) if (l < 0).any() else -1 for l in label]
    np.testing.assert_array_equal(res["outcomes"]["fail_step"], first_fail)
    doomed = int((base < 0).sum())
    assert [(r["lead"], r["mode"]) for r in res["lead_rows"]] == [(k, m) for k in leads for m in ("fast", "hold", "back")]
    assert np.asarray(res["outcomes"]["by_lead"]).shape == (len(leads), 3, doomed)
    np.testing.assert_allclose(res["outcomes"]["pull_speed"],
                               [float(P.sample_params(jax.random.split(k)[1])["pull_speed"]) for k in keys], rtol=1e-6)
    # Held before the middle block moves, no episode can succeed (success needs it pulled out).
    hold55 = next(i for i, r in enumerate(res["rows"]) if r["t_switch"] == 55 and r["mode"] == "hold")
    assert res["rows"][hold55]["success"] == 0.0
    # The summary's shares are those of the raw outcomes.
    o = np.asarray(res["outcomes"]["intervened"])[0, 0]
    if doomed:
        assert res["rows"][0]["doomed_failed"] == pytest.approx(float(np.mean(o[base < 0] < 0)))


@pytest.mark.parametrize("flag, value", [("--bound", "2"), ("--episodes", "0"), ("--batch", "0")])
def test_bad_options_are_refused_before_anything_is_written(tmp_path, flag, value):
    from experiments import block_recovery

    with pytest.raises(ValueError, match=flag):
        block_recovery.run(block_recovery.parser().parse_args(["--preset", "smoke", "--out", str(tmp_path / "o"), flag, value]))
    assert not (tmp_path / "o").exists()
