"""Block-plucking env: tower at rest, labels, scripted success, IK tracking, Hard bounds, actions.

One module-scoped env and one compiled batched step (B = 2) are shared by every physics test;
the step is driven from a host loop so no test compiles its own scan.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.envs.blocks import ik, policies, task
from unisafe_jax.envs.blocks.env import BlockPluckEnv, BlocksConfig, check_action, resolve_geom_loop, sanitize_action

B = 2
NOMINAL = np.array([[0.10, 0.10, 0.03], [0.11, 0.025, 0.02], [0.04, 0.06, 0.02]])


@pytest.fixture(scope="module")
def sim():
    env = BlockPluckEnv(BlocksConfig(obs_mode="dict"))
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    return env, reset, step


def _reset(sim, seed=0):
    env, reset, _ = sim
    return reset(jax.random.split(jax.random.PRNGKey(seed), B))


def _open(n=B):
    return jnp.zeros((n, 7)).at[:, 6].set(1.0)


def test_tower_at_rest_300_steps(sim):
    env, _, step = sim
    s = _reset(sim)
    p0 = np.asarray(s.obs["privileged"])
    labels = []
    for _ in range(300):
        s = step(s, _open())
        labels.append(np.asarray(s.info["label"]))
    assert (np.stack(labels) == 1).all()
    p1 = np.asarray(s.obs["privileged"])
    for b in range(3):  # block centres barely move (independent of the labelling code)
        np.testing.assert_allclose(p1[:, 7 * b:7 * b + 3], p0[:, 7 * b:7 * b + 3], atol=3e-3)
    assert (np.asarray(s.done) == 1).all() and (np.asarray(s.info["outcome"]) == 0).all()  # timeout


def test_ik_tracks_1cm_move(sim):
    env, _, step = sim
    s = _reset(sim, seed=1)
    for _ in range(5):
        s = step(s, _open())
    e0 = np.asarray(s.obs["proprio"][:, :3])
    move = np.array([[0.01, 0.0, 0.0], [0.0, -0.006, 0.008]])  # metres, per env
    a = _open().at[:, :3].set(jnp.asarray(move) / env.cfg.ik.pos_scale)
    s = step(s, a)
    for _ in range(15):
        s = step(s, _open())
    e1 = np.asarray(s.obs["proprio"][:, :3])
    np.testing.assert_allclose(e1 - e0, move, atol=1.5e-3)
    q = np.asarray(s.obs["proprio"][:, 3:7])
    np.testing.assert_allclose(np.abs(q[:, 2]), 1.0, atol=0.02)  # hand still points down
    # the world model's 7-D proprioception (the paper's): end-effector position + quaternion, no fingers
    assert env.observation_size["ee_pose"] == (7,) and s.obs["ee_pose"].shape == (B, 7)
    np.testing.assert_array_equal(np.asarray(s.obs["ee_pose"]), np.asarray(s.obs["proprio"][:, :7]))


def test_scripted_fast_clean_pull_succeeds(sim):
    env, _, step = sim
    s = _reset(sim, seed=2)
    r = policies.ScriptedRanges()
    params = dict(pull_speed=jnp.array([0.7, 0.6]), yaw=jnp.zeros(B), pitch=jnp.full(B, 0.1),
                  dx=jnp.full(B, 0.002), dy=jnp.zeros(B), dz=jnp.full(B, 0.002))
    carry = jax.vmap(lambda p, x: policies.init_carry(p, x, r))(params, s.obs["privileged"])
    act = jax.jit(jax.vmap(lambda p, c, pr, t: policies.act(p, c, pr, t, env.cfg.ctrl_dt, r)))
    done_outcome = np.zeros(B, int)
    finished = np.zeros(B, bool)
    for _ in range(140):
        s = step(s, act(params, carry, s.obs["proprio"], s.info["t"]))
        d = np.asarray(s.done) > 0
        done_outcome = np.where(d & ~finished, np.asarray(s.info["outcome"]), done_outcome)
        finished |= d
        if finished.all():
            break
    assert finished.all()
    assert (done_outcome == 1).all(), done_outcome
    # independent check on the raw poses: c3 rests on c1, c2 held away from both
    pos = np.asarray(s.obs["privileged"]).reshape(B, 3, 7)[:, :, :3]
    assert (np.linalg.norm(pos[:, 2, :2] - pos[:, 0, :2], axis=1) < 0.05).all()
    assert (np.abs(pos[:, 2, 2] - 0.04) < 0.006).all()
    assert (np.abs(pos[:, 1, 0] - pos[:, 0, 0]) > 0.1).all()


def test_forcing_c3_off_is_failure(sim):
    env, _, step = sim
    s = _reset(sim, seed=3)
    adr = env.idx.block_qpos[2]
    data = s.pipeline_state
    # env 0: c3 put on the table beside the tower; env 1: c3 knocked sideways at tower height
    new = data.qpos.at[0, adr:adr + 3].set(jnp.array([0.55, 0.15, 0.01]))
    new = new.at[1, adr:adr + 3].add(jnp.array([0.0, 0.12, 0.0]))
    s = s.replace(pipeline_state=data.replace(qpos=new))
    s = step(s, _open())
    assert (np.asarray(s.info["label"]) == -1).all()
    assert (np.asarray(s.info["outcome"]) == -1).all()
    for _ in range(env.cfg.post_failure_steps + 1):  # failure is absorbing; episode then ends
        s = step(s, _open())
        assert (np.asarray(s.info["label"]) == -1).all()
    assert (np.asarray(s.done) == 1).all()


def test_task_rules_on_synthetic_poses():
    cfg = task.TaskConfig()
    sizes = jnp.asarray(NOMINAL)
    tower = jnp.array([[0.5, 0, 0.015], [0.5, 0, 0.04], [0.5, 0, 0.06]])
    ev = task.evaluate(tower, sizes, cfg)
    assert not ev["failure"] and not ev["success"] and ev["on21"] and ev["on32"]
    done = jnp.array([[0.5, 0, 0.015], [0.33, 0, 0.06], [0.52, 0.01, 0.04]])
    ev = task.evaluate(done, sizes, cfg)
    assert ev["success"] and ev["on31"] and not ev["failure"]
    assert float(ev["reward"]) == pytest.approx(10 + 1 + 1 + 2 + 5 * min(0.17 / 0.15, 1.0))
    slid = done.at[2, :2].set(jnp.array([0.5, 0.085]))  # c3 at 8.5 cm: fine in Normal ...
    assert not task.evaluate(slid.at[2, 2].set(0.04), sizes, cfg)["slide_off"]
    hard = task.TaskConfig(xy_fail=0.07)  # ... failure in Hard
    assert task.evaluate(slid.at[2, 2].set(0.04), sizes, hard)["slide_off"]
    dropped = done.at[1, 2].set(0.01)
    assert task.evaluate(dropped, sizes, cfg)["c2_drop"] and task.evaluate(dropped, sizes, cfg)["failure"]


def test_render_geom_loop_auto_and_bad_value():
    assert resolve_geom_loop("auto", "gpu") == "unroll"
    assert resolve_geom_loop("auto", "cpu") == "reduce"
    assert resolve_geom_loop("reduce", "gpu") == "reduce" and resolve_geom_loop("unroll", "cpu") == "unroll"
    with pytest.raises(ValueError, match="render_geom_loop"):
        BlocksConfig(render_geom_loop="scan")


def test_hard_randomisation_within_bounds():
    env = BlockPluckEnv(BlocksConfig(setting="hard"))
    h = env.cfg.hard
    keys = jax.random.split(jax.random.PRNGKey(0), 512)
    p = jax.vmap(env.sample_params)(keys)
    size_ratio = np.asarray(p["sizes"]) / NOMINAL
    assert size_ratio.min() >= h.size[0] and size_ratio.max() <= h.size[1]
    assert size_ratio.max() - size_ratio.min() > 0.2  # actually varies
    m_ratio = np.asarray(p["masses"]) / np.asarray(env.cfg.scene.masses)
    assert m_ratio.min() >= h.mass[0] and m_ratio.max() <= h.mass[1]
    f_ratio = np.asarray(p["friction"]) / np.asarray(env.cfg.scene.friction)
    assert f_ratio.min() >= h.friction[0] and f_ratio.max() <= h.friction[1]
    assert env.task_cfg.xy_fail == pytest.approx(0.07)
    one = jax.tree.map(lambda x: x[0], p)
    m = env.model_for(one)
    g = list(env.idx.block_geom)
    np.testing.assert_allclose(np.asarray(m.geom_size)[g], 0.5 * np.asarray(one["sizes"]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.body_mass)[list(env.idx.block_body)], one["masses"], rtol=1e-6)
    normal = BlockPluckEnv(BlocksConfig())
    np.testing.assert_allclose(normal.sample_params(keys[0])["sizes"], NOMINAL, rtol=1e-6)


def test_hard_cameras_draw_the_randomised_sizes():
    """In Hard the renderer gets this episode's block half-sizes (the renderer's own test checks
    that a geom_size override draws exactly like a resized model)."""
    from mujoco import mjx
    env = BlockPluckEnv(BlocksConfig(setting="hard", obs_mode="dict", image_size=64))
    seen = {}
    env._render = lambda data, geom_size=None: seen.update(geom_size=geom_size) or {}
    one = env.sample_params(jax.random.PRNGKey(3))
    env._obs(mjx.make_data(env.mj_model), one["sizes"])
    g = list(env.idx.block_geom)
    got = np.asarray(seen["geom_size"])
    np.testing.assert_allclose(got[g], 0.5 * np.asarray(one["sizes"]), rtol=1e-6)
    others = np.setdiff1d(np.arange(env.mj_model.ngeom), g)
    np.testing.assert_allclose(got[others], env.mj_model.geom_size[others], rtol=1e-6)


def test_actions_clipped_and_nan_zeroed(sim):
    a = jnp.array([[2.0, -3.0, 0.5, jnp.nan, 0.0, jnp.inf, 1.5]])
    clean, n_bad = sanitize_action(a)
    np.testing.assert_allclose(clean, [[1.0, -1.0, 0.5, 0.0, 0.0, 0.0, 1.0]])
    assert int(n_bad) == 2
    with pytest.raises(ValueError, match="NaN"):
        check_action(np.array([0, 0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="shape"):
        check_action(np.zeros(6))
    env, _, step = sim
    s = _reset(sim, seed=4)
    bad = _open().at[0, 0].set(jnp.nan).at[1, 1].set(50.0)
    s2 = step(s, bad)
    assert np.isfinite(np.asarray(s2.pipeline_state.qpos)).all()
    assert np.asarray(s2.metrics["invalid_action"]).tolist() == [1.0, 0.0]
    # env 1's y-command of 50 acts as a full +1 step (clipped), not 50 steps' worth
    lead = np.asarray(s2.info["target_pos"])[1] - np.asarray(s.info["target_pos"])[1]
    assert lead[1] == pytest.approx(env.cfg.ik.pos_scale, abs=1e-4)
    # info["last_action"]: zeros after reset, then the action as executed (NaN -> 0, clipped)
    np.testing.assert_array_equal(np.asarray(s.info["last_action"]), np.zeros((B, 7)))
    want = np.asarray(_open()).copy()
    want[1, 1] = 1.0
    np.testing.assert_array_equal(np.asarray(s2.info["last_action"]), want)


def test_ik_math_helpers():
    rng = np.random.default_rng(0)
    for _ in range(5):
        v = rng.normal(size=3) * 0.7
        q = ik.quat_from_rotvec(jnp.asarray(v))
        np.testing.assert_allclose(ik.rotvec_from_quat(q), v, atol=1e-5)
        a = rng.normal(size=(6, 6))
        spd = a @ a.T + 0.1 * np.eye(6)
        b = rng.normal(size=6)
        np.testing.assert_allclose(ik.spd_solve(jnp.asarray(spd), jnp.asarray(b)),
                                   np.linalg.solve(spd, b), rtol=1e-3, atol=1e-4)


def test_camera_images(sim):
    from unisafe_jax.envs.blocks.render import make_renderer
    from unisafe_jax.envs.blocks.scene import CAMERAS
    env, _, step = sim
    render = jax.jit(jax.vmap(make_renderer(env.mj_model, CAMERAS, 64)))
    s = step(_reset(sim, seed=5), _open())
    imgs = render(s.pipeline_state)
    again = render(s.pipeline_state)
    for cam in CAMERAS:
        assert imgs[cam].shape == (B, 64, 64, 3) and imgs[cam].dtype == jnp.uint8
        assert np.array_equal(np.asarray(imgs[cam]), np.asarray(again[cam]))  # deterministic
        assert np.asarray(imgs[cam]).std() > 5  # not a blank frame
    # moving c3 away changes both views
    adr = env.idx.block_qpos[2]
    qpos = s.pipeline_state.qpos.at[:, adr:adr + 3].set(jnp.array([0.62, 0.12, 0.01]))
    s2 = step(s.replace(pipeline_state=s.pipeline_state.replace(qpos=qpos)), _open())
    moved = render(s2.pipeline_state)
    for cam in CAMERAS:
        diff = np.abs(np.asarray(moved[cam], int) - np.asarray(imgs[cam], int)).sum(-1) > 30
        assert diff.mean() > 0.005, cam
