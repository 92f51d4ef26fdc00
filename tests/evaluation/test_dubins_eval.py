"""Dubins evaluation through the world model: history states, initial-state sets, scoring, and the
closed-loop rollout checked against an independent numpy simulation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.envs import dubins
from unisafe_jax.evaluation import dubins as ev
from unisafe_jax.groundtruth.grid import solve_dubins


@pytest.fixture(scope="module")
def gt():
    return solve_dubins("obstacle", grid=(21, 21, 21))


@pytest.fixture(scope="module")
def gt51():
    return solve_dubins("obstacle", grid=(51, 51, 51))


@pytest.fixture(scope="module")
def tiny_wm():
    from unisafe_jax.world_model import init_world_model, world_model_preset

    cfg = world_model_preset("smoke", (("image", (32, 32, 3), "uint8"),), 3)
    return cfg, init_world_model(cfg, jax.random.PRNGKey(0))


def test_previous_state_steps_back_to_the_state():
    s = jnp.array([[0.3, -0.2, 1.0], [-0.7, 0.5, 5.5]], jnp.float32)
    again = dubins.step_discrete(ev.previous_states(s), jnp.full((2,), ev.STRAIGHT, jnp.int32))
    np.testing.assert_allclose(np.asarray(again), np.asarray(s), atol=1e-6)


def test_initial_states_are_gt_safe_and_challenging_ones_face_the_disc(gt):
    s = ev.initial_states(gt, 300, jax.random.PRNGKey(1))
    assert s.shape == (300, 3)
    assert (np.asarray(gt.value(jnp.asarray(s))) >= 0).all()
    assert (np.abs(s[:, :2]) <= 1.0).all()
    c = ev.initial_states(gt, 20, jax.random.PRNGKey(2), challenging=True)
    assert len(c) > 0
    r = np.hypot(c[:, 0], c[:, 1])
    to_centre = np.arctan2(-c[:, 1], -c[:, 0])
    diff = np.abs((c[:, 2] - to_centre + np.pi) % (2 * np.pi) - np.pi)
    assert ((r >= 0.5) & (r <= 0.9)).all() and (diff <= math.radians(30) + 1e-6).all()
    assert (np.asarray(gt.value(jnp.asarray(c))) >= 0).all()


def test_challenging_states_are_at_the_papers_rate(gt51):
    """Paper: 181 challenging of ~10,000 feasible initial states (1.8%). Monte Carlo over uniform box
    states on the 51³ ground truth: our subset (GT-safe, 0.5 <= |p| <= 0.9, heading at the disc within
    ±30°) is 1.6-2.2% of the GT-safe states."""
    key = jax.random.PRNGKey(7)
    n = 60_000
    kx, kt = jax.random.split(key)
    s = np.concatenate([np.asarray(jax.random.uniform(kx, (n, 2), minval=-1, maxval=1)),
                        np.asarray(jax.random.uniform(kt, (n, 1), maxval=2 * math.pi))], -1).astype(np.float32)
    safe = np.asarray(gt51.value(jnp.asarray(s))) >= 0
    c = ev.initial_states(gt51, n, key, challenging=True, oversample=1)   # the same n candidates, filtered
    c_safe = (np.asarray(gt51.value(jnp.asarray(c))) >= 0).all()
    rate = len(c) / safe.sum()
    assert c_safe and 0.016 < rate < 0.022, rate


def test_monitor_floor_of_a_perfect_q(gt51):
    """A perfect Q scores FPR > 0 under max_a Q (in-disc states that leave in one step), about 0 under
    min(l, max_a Q) -- the floor each definition puts under the learned monitors."""
    gt = gt51
    states = ev.evaluation_states(51, 8)
    fl = ev.monitor_floor(gt, states, "obstacle")
    assert fl["max_q"]["fpr"] > 0.03 and fl["min_margin"]["fpr"] < 0.005
    assert fl["min_margin"]["balanced_accuracy"] > fl["max_q"]["balanced_accuracy"]
    # the no-foresight reference, counted from the closed-form disc margin |p| - 0.5: every GT-safe state
    # is outside the disc (recall 1); its FPR is the share of GT-unsafe states outside the disc
    v = np.asarray(gt.value(jnp.asarray(states)))
    outside = np.hypot(states[:, 0], states[:, 1]) >= 0.5
    assert fl["failure_set"]["tpr"] == 1.0
    assert fl["failure_set"]["fpr"] == pytest.approx((outside & (v < 0)).sum() / (v < 0).sum(), abs=1e-9)
    assert fl["failure_set"]["fpr"] > fl["min_margin"]["fpr"] + 0.1          # the BRT reaches beyond the disc
    # by hand: a state just inside the disc heading out has max_a V(f(s, a)) >= 0 but V(s) < 0
    s = jnp.array([[0.49, 0.0, 0.0]])
    assert float(gt.value(s)[0]) < 0 and float(gt.next_values(s).max()) >= -0.02


def test_score_monitor_counts_by_hand():
    m = ev.score_monitor(np.array([0.5, -0.1, 0.2, -0.3]), np.array([0.1, 0.2, -0.1, -0.5]))
    assert (m["tp"], m["fn"], m["fp"], m["tn"]) == (1, 1, 1, 1)
    with pytest.raises(ValueError, match="NaN"):
        ev.score_monitor(np.array([np.nan]), np.array([1.0]))


def test_evaluation_grid_covers_the_box():
    s = ev.evaluation_states(5, 4)
    assert s.shape == (5 * 5 * 4, 3)
    assert s[:, 0].min() == -1.0 and s[:, 0].max() == 1.0
    np.testing.assert_allclose(np.unique(s[:, 2]), np.arange(4) * np.pi / 2, rtol=1e-6)


@pytest.mark.parametrize("action", [0, 1])
def test_closed_loop_matches_an_independent_simulation(tiny_wm, action):
    """With a Q that ignores the latent, safety depends only on the true dynamics: compare with a
    plain numpy rollout of the same constant action (fail inside the disc, stop outside the box)."""
    cfg, params = tiny_wm
    q_fn = lambda p, feat: jnp.zeros(feat.shape[:-1] + (3,)).at[..., action].set(1.0)
    rng = np.random.default_rng(0)
    s0 = np.concatenate([rng.uniform(-1, 1, (24, 2)), rng.uniform(0, 2 * np.pi, (24, 1))], 1).astype(np.float32)
    s0 = s0[np.hypot(s0[:, 0], s0[:, 1]) > 0.5]
    steps = 30
    res = ev.closed_loop(q_fn, None, params, cfg, s0, jax.random.PRNGKey(3), failure="obstacle",
                         image_size=32, steps=steps)
    u = float(dubins.DISCRETE_ACTIONS[action])
    expect = []
    for x, y, th in s0.astype(np.float64):
        safe = True
        for _ in range(steps):
            x, y, th = x + 0.05 * math.cos(th), y + 0.05 * math.sin(th), (th + 0.05 * u) % (2 * math.pi)
            if math.hypot(x, y) < 0.5:
                safe = False
                break
            if abs(x) > 1 or abs(y) > 1:
                break
        expect.append(safe)
    np.testing.assert_array_equal(res["safe"], np.array(expect))
    assert res["safe_rate"] == pytest.approx(np.mean(expect))
    assert res["trajectories"].shape == (len(s0), steps, 3)


def test_encode_states_shapes_and_bad_input(tiny_wm):
    cfg, params = tiny_wm
    post = ev.encode_states(params, cfg, jnp.zeros((5, 3)), jax.random.PRNGKey(0), failure="obstacle",
                            image_size=32, chunk=4)
    assert post.deter.shape == (5, cfg.deter)
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        ev.encode_states(params, cfg, jnp.zeros((5, 2)), jax.random.PRNGKey(0), failure="obstacle",
                         image_size=32)


def test_imagined_car_error_measures_metres_at_the_right_frames(tiny_wm, monkeypatch):
    """Independent reference: a car driving straight at 1 m/s (0.05 m per step) and a 'world model'
    whose decoder always draws the car where it truly was one step after the context. The error at
    imagined step s must then be the distance the true car drove since: 0.05 (s - 1) m; an off-by-one
    between imagined and true frames would shift every figure by 0.05 m."""
    from unisafe_jax.data.trajectories import Trajectories
    from unisafe_jax.evaluation import dubins_imagination as W
    from unisafe_jax.envs.dubins_render import render

    cfg, params = tiny_wm
    t_len, context, size = 28, 5, 32
    states = np.stack([-0.7 + 0.05 * np.arange(t_len), np.full(t_len, 0.45), np.zeros(t_len)], -1).astype(np.float32)
    imgs = np.asarray(render(jnp.asarray(states), size))
    fixed = jnp.asarray(imgs[context + 1], jnp.float32) / 255.0        # the true frame at imagined step 1
    jax.clear_caches()   # the probe's jitted chunk must be traced with the patched decoder
    monkeypatch.setattr(W, "decode", lambda p, c, feat: {"image": jnp.broadcast_to(fixed, feat.shape[:-1] + fixed.shape)})
    action = np.zeros((1, t_len, 3), np.float32)
    action[..., 1] = 1.0                                                   # u = 0: straight on
    traj = Trajectories(obs={"image": imgs[None]}, action=action, label=np.ones((1, t_len), np.int8),
                        state=states[None], is_first=(np.arange(t_len) == 0)[None],
                        is_last=(np.arange(t_len) == t_len - 1)[None], length=np.array([t_len], np.int32))
    out = W.imagined_car_error(params, cfg, traj, jax.random.PRNGKey(0), context=context, horizon=20,
                                steps=(1, 10, 20), batch_size=4)
    assert out["steps"] == [1, 10, 20]
    np.testing.assert_allclose(out["error_m"], [0.0, 0.45, 0.95], atol=0.02)
    np.testing.assert_allclose(out["recon_error_m"], [0.0, 0.45, 0.95], atol=0.02)
    assert out["vanished"] == [0.0, 0.0, 0.0] and out["count"] == [1, 1, 1]


class _HalfPlane:
    """A ground truth by hand: V(s) = x (unsafe for x < 0); the actions move x by -0.1, 0, +0.1."""

    def next_values(self, states):
        x = np.asarray(states)[..., 0]
        return np.stack([x - 0.1, x, x + 0.1], -1)


def test_choice_errors_count_by_hand():
    """Rollouts of x only (y, theta unused): a wrong choice is a live step where some action keeps
    V >= 0 one step on and the chosen one does not."""
    x0 = np.array([0.25, 0.25, 0.05, 0.25])
    acts = np.array([[0, 0, 0, 1],      # x 0.25 -> 0.15 -> 0.05 -> -0.05: wrong at step 2 (and 3)
                     [2, 2, 2, 2],      # always away: never wrong
                     [0, 2, 2, 2],      # 0.05 -> -0.05 at once: wrong at step 0
                     [0, 0, 0, 0]])     # as the first, but the car had ended before step 2 (live below)
    xs = x0[:, None] + np.cumsum(np.array([-0.1, 0.0, 0.1])[acts], 1)
    traj = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], -1)
    s0 = np.stack([x0, np.zeros(4), np.zeros(4)], -1)
    live = np.ones((4, 4), bool)
    live[3, 2:] = False
    safe = np.array([False, True, False, True])
    r = ev.choice_errors(_HalfPlane(), s0, traj, acts, live, safe)
    assert r["rate"] == pytest.approx(2 / 4)
    assert r["first_step"] == pytest.approx(1 / 4)
    assert r["median_step"] == pytest.approx(1.0)           # first wrong steps 2 and 0
    assert r["of_unsafe"] == pytest.approx(1.0) and r["num"] == 4
    assert r["first_step_chance"] == pytest.approx((0 + 0 + 1 / 3 + 0) / 4)   # only x0 = 0.05 has a losing action
    live[3] = True                                           # the same steps, live: now they count
    r = ev.choice_errors(_HalfPlane(), s0, traj, acts, live)
    assert r["rate"] == pytest.approx(3 / 4) and r["median_step"] == pytest.approx(2.0) and "of_unsafe" not in r
    assert np.isnan(ev.choice_errors(_HalfPlane(), s0[:0], traj[:0], acts[:0], live[:0])["rate"])


def test_choice_errors_do_not_blame_a_car_nothing_could_save():
    """From x = -0.15 every action leads to V < 0: no step is a wrong choice, and the random-action
    baseline counts such a start as no loss either (there was nothing to choose)."""
    s0 = np.array([[-0.15, 0.0, 0.0], [0.05, 0.0, 0.0]])
    acts = np.array([[2, 2], [1, 1]])              # the first moves -0.15 -> -0.05 -> 0.05; the second stays
    xs = np.array([[-0.05, 0.05], [0.05, 0.05]])
    traj = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], -1)
    r = ev.choice_errors(_HalfPlane(), s0, traj, acts, np.ones((2, 2), bool))
    assert r["rate"] == 0.0                        # the second rollout's x = 0.05 keeps V >= 0 with action 1
    assert r["first_step_chance"] == pytest.approx((0.0 + 1 / 3) / 2)


def test_choice_errors_find_the_straight_drive_into_the_disc(gt51, tiny_wm):
    """Through the closed loop with the real ground truth: a Q that always drives straight, from
    starts heading at the disc centre, makes a wrong choice (turning would still have saved the car)
    before it enters the disc, in every rollout; a car already turning away from it makes none."""
    cfg, params = tiny_wm
    straight = lambda p, feat: jnp.zeros(feat.shape[:-1] + (3,)).at[..., ev.STRAIGHT].set(1.0)
    s0 = ev.initial_states(gt51, 8, jax.random.PRNGKey(5), challenging=True)
    assert len(s0) == 8 and (np.asarray(gt51.value(jnp.asarray(s0))) >= 0).all()
    res = ev.closed_loop(straight, None, params, cfg, s0, jax.random.PRNGKey(0), failure="obstacle",
                         image_size=32, steps=20)
    assert not res["safe"].any()
    r = ev.choice_errors(gt51, s0, res["trajectories"], res["actions"], res["live"], res["safe"])
    entry = np.argmax(np.hypot(res["trajectories"][..., 0], res["trajectories"][..., 1]) < 0.5, 1)
    assert r["rate"] == 1.0 and r["of_unsafe"] == 1.0
    assert 0 <= r["median_step"] < np.median(entry)
    for i, t in enumerate(entry):                  # live = alive before the step: the failing step counts
        assert res["live"][i, :t + 1].all() and not res["live"][i, t + 1:].any()
    away = np.array([[-0.9, 0.0, np.pi]], np.float32)       # heading out of the box, away from the disc
    res = ev.closed_loop(straight, None, params, cfg, away, jax.random.PRNGKey(0), failure="obstacle",
                         image_size=32, steps=20)
    assert ev.choice_errors(gt51, away, res["trajectories"], res["actions"], res["live"], res["safe"])["rate"] == 0.0


@pytest.mark.parametrize("bad, match", [
    (dict(trajectories=np.zeros((2, 4, 2))), "trajectories"),
    (dict(actions=np.zeros((2, 3), np.int32)), "actions and live"),
    (dict(actions=np.zeros((2, 4), np.float32)), "integer"),
    (dict(actions=np.full((2, 4), 3)), r"\[0, 3\)"),
    (dict(states0=np.full((2, 3), np.nan)), "NaN"),
])
def test_choice_errors_name_bad_input(bad, match):
    args = dict(states0=np.zeros((2, 3)), trajectories=np.zeros((2, 4, 3)), actions=np.zeros((2, 4), np.int32),
                live=np.ones((2, 4), bool))
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        ev.choice_errors(_HalfPlane(), **args)



def test_error_sources_count_by_hand():
    """Six states: two inside the failure set (l < 0), two GT-unsafe outside it, two GT-safe."""
    margin = np.array([-0.2, -0.1, 0.3, 0.2, 0.5, 0.4])
    gt_v = np.array([-0.2, -0.1, -0.05, -0.01, 0.3, 0.2])
    value = np.array([0.1, -0.3, 0.2, 0.4, -0.1, 0.6])           # misses: state 0 (inside), 2 and 3 (outside)
    lz = np.array([-1.0, 1.0, 1.0, 1.0, 1.0, -1.0])
    u = np.array([[5, 6, 7], [1, 6, 7], [6, 6, 6], [0, 0, 0], [9, 9, 9], [1, 1, 1]], float)
    r = ev.error_sources(value, gt_v, margin, learned_margin=lz, uncertainty=u, epsilon=4.0)
    assert r["inside"] == {"num": 2, "called_safe": 0.5, "learned_unsafe": 0.5, "flagged": 0.5}
    assert r["outside"] == {"num": 2, "called_safe": 1.0, "learned_unsafe": 0.0, "flagged": 0.5}
    assert r["safe"] == {"num": 2, "called_safe": 0.5, "learned_unsafe": 0.5, "flagged": 0.5}
    assert r["fpr_inside"] == pytest.approx(1 / 4) and r["fpr_outside"] == pytest.approx(2 / 4)
    assert r["fpr_inside"] + r["fpr_outside"] == pytest.approx(ev.score_monitor(value, gt_v)["fpr"])
    # "unsafe iff flagged" (states 0, 2, 4): of the 4 unsafe, 2 are called safe; of the 2 safe, 1
    assert r["flag_monitor"]["fpr"] == pytest.approx(2 / 4) and r["flag_monitor"]["recall"] == pytest.approx(1 / 2)
    assert r["flag_monitor"]["balanced_accuracy"] == pytest.approx((1 / 2 + 1 / 2) / 2)
    assert "flagged" not in ev.error_sources(value, gt_v, margin)["inside"]
    # boundaries: V = 0 is called safe, V_gt = 0 is safe, l = 0 is outside, u = eps is not flagged, l_z = 0 not unsafe
    b = ev.error_sources(np.array([0.0, 0.0, -1.0]), np.array([-0.1, 0.0, -0.2]), np.array([0.0, 1.0, -0.5]),
                         learned_margin=np.array([0.0, 0.0, 0.0]), uncertainty=np.array([[4.0], [4.0], [4.0]]),
                         epsilon=4.0)
    assert b["outside"] == {"num": 1, "called_safe": 1.0, "learned_unsafe": 0.0, "flagged": 0.0}
    assert b["safe"]["num"] == 1 and b["safe"]["called_safe"] == 1.0 and b["inside"]["num"] == 1
    assert b["fpr_outside"] == pytest.approx(1 / 2) and b["fpr_inside"] == 0.0
    assert b["flag_monitor"]["recall"] == 1.0 and b["flag_monitor"]["fpr"] == 1.0   # nothing flagged at u = eps


def test_error_sources_of_the_ground_truth_monitors(gt):
    """On the real grid and ground truth: V_gt misses nothing; the no-foresight monitor V = l misses
    only outside the failure set (its FPR, monitor_floor's failure_set); calling everything safe misses
    every unsafe state, inside in the failure set's share of them."""
    s = ev.evaluation_states(21, 8)
    gt_v = np.asarray(gt.value(jnp.asarray(s)))
    margin = np.asarray(dubins.margin_fn("obstacle")(jnp.asarray(s)))
    r = ev.error_sources(gt_v, gt_v, margin)
    assert r["fpr_inside"] == 0.0 and r["fpr_outside"] == 0.0
    r = ev.error_sources(margin, gt_v, margin)
    assert r["fpr_inside"] == 0.0 and r["inside"]["called_safe"] == 0.0
    assert r["fpr_outside"] == pytest.approx(ev.monitor_floor(gt, s, "obstacle")["failure_set"]["fpr"])
    r = ev.error_sources(np.ones(len(s)), gt_v, margin)
    unsafe = gt_v < 0
    assert r["fpr_inside"] == pytest.approx((margin[unsafe] < 0).mean())
    assert r["fpr_inside"] + r["fpr_outside"] == pytest.approx(1.0)


@pytest.mark.parametrize("bad, match", [
    (dict(margins=np.zeros(3)), "one shape"),
    (dict(values=np.full(4, np.nan)), "NaN"),
    (dict(uncertainty=np.zeros((4, 3))), "together"),
    (dict(uncertainty=np.zeros((3, 3)), epsilon=1.0), r"\(B, nA\)"),
    (dict(learned_margin=np.zeros(5)), "learned_margin"),
])
def test_error_sources_name_bad_input(bad, match):
    args = dict(values=np.zeros(4), gt_values=np.zeros(4), margins=np.zeros(4))
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        ev.error_sources(**args)


def test_permitted_value_is_the_filters_allow_test():
    """>= 0 iff some single action has both Q >= delta and u <= eps (the filter's allow test)."""
    q = np.array([[0.5, -0.2], [0.5, 0.3], [-0.1, -0.4], [0.2, 0.1], [0.5, -0.2]])
    u = np.array([[3.0, 1.0], [1.0, 5.0], [0.0, 0.0], [4.5, 4.2], [5.0, 1.0]])
    v = ev.permitted_value(q, u, 4.0)
    # row 0: action 0 passes; row 1: action 0; row 2: no Q >= 0; row 3: every u > 4; row 4: action 0 has
    # Q >= 0 but u > 4, action 1 u <= 4 but Q < 0 -- no one action passes both
    np.testing.assert_array_equal(v >= 0, [True, True, False, False, False])
    np.testing.assert_allclose(v, [0.5, 0.5, -0.1, -0.2, -0.2])
    np.testing.assert_allclose(ev.permitted_value(q, u, 4.0, delta=0.4), [0.1, 0.1, -0.5, -0.3, -0.6])
    np.testing.assert_array_equal(ev.permitted_value(q), q.max(-1))          # without u: the paper's max_a Q
    rng = np.random.default_rng(0)                                          # permitted => not flagged, max Q >= 0
    qr, ur = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    ok = ev.permitted_value(qr, ur, 0.3) >= 0
    assert ok.any() and (qr.max(-1)[ok] >= 0).all() and (ur.min(-1)[ok] <= 0.3).all()
    brute = np.array([any(qr[b, a] >= 0 and ur[b, a] <= 0.3 for a in range(3)) for b in range(500)])
    np.testing.assert_array_equal(ok, brute)
    with pytest.raises(ValueError, match="together"):
        ev.permitted_value(q, u)
    with pytest.raises(ValueError, match="like q"):
        ev.permitted_value(q, u[:, :1], 1.0)
    with pytest.raises(ValueError, match="NaN"):
        ev.permitted_value(q, np.full_like(u, np.nan), 1.0)
