"""Exceedance rates and the toy value they imply (issue 30): the toy value against its closed form
and a Monte Carlo of the Bellman recursion; the measured rates against an independent per-step
recomputation on a tiny random world model."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax.evaluation.exceedance import exceedance_rates, implied_values, tolerated_rate, toy_value


def test_toy_value_closed_form_and_tolerated_rate():
    for g, p in ((0.9, 0.05), (0.99, 0.01), (0.5, 0.3)):
        closed = ((1 - p) * (1 - g) - p) / (1 - g * (1 - p))
        assert toy_value(p, g) == pytest.approx(closed, abs=1e-8)
    # V > delta needs p < (1 - g)(1 - delta) / (2 - g + delta g): 8.2e-5 at gamma 0.9999 (issue 30: "p < 1e-4")
    g, d = 0.9999, 0.1
    assert tolerated_rate(g, d) == pytest.approx((1 - g) * (1 - d) / (2 - g + d * g), rel=1e-6)
    # terminal horizon 30 at the authors' end gamma 0.988: the issue's "up to p ~ 2.4 %"
    assert tolerated_rate(0.988, 0.1, 30) == pytest.approx(0.024, abs=0.001)
    # a terminal horizon of 1 is the margin alone: E[l] = 1 - 2p
    assert toy_value(0.2, 0.9, 1) == pytest.approx(0.6)
    with pytest.raises(ValueError, match="gamma"):
        toy_value(0.1, 1.0)
    with pytest.raises(ValueError, match="per-step"):
        toy_value(np.full(3, 0.1), 0.9, 4)


def test_toy_value_matches_a_monte_carlo_of_the_recursion():
    """Fitted-Q style: V_k is the mean over sampled margins of (1 - g) l + g min(l, V_{k+1})."""
    rng = np.random.default_rng(0)
    rates = np.linspace(0.01, 0.2, 10)
    g, n = 0.95, 400_000
    v = None
    for k in range(9, -1, -1):
        lk = np.where(rng.random(n) < rates[k], -1.0, 1.0)
        v = lk.mean() if v is None else np.mean((1 - g) * lk + g * np.minimum(lk, v))
    assert toy_value(rates, g, 10) == pytest.approx(v, abs=0.01)


@pytest.fixture(scope="module")
def tiny():
    from unisafe_jax.data.trajectories import Trajectories
    from unisafe_jax.world_model import WorldModel, init_world_model, world_model_preset

    cfg = world_model_preset("smoke", (("vec", (4,), "float32"),), action_dim=2)
    wm = WorldModel(config=cfg, params=init_world_model(cfg, jax.random.PRNGKey(0)))
    n, t = 6, 12
    rng = np.random.default_rng(1)
    length = np.array([12, 12, 10, 7, 3, 12], np.int32)
    traj = Trajectories(obs={"vec": rng.normal(size=(n, t, 4)).astype(np.float32)},
                        action=rng.uniform(-1, 1, (n, t, 2)).astype(np.float32), label=np.ones((n, t), np.int8),
                        state=np.zeros((n, t, 1), np.float32), is_first=np.arange(t)[None].repeat(n, 0) == 0,
                        is_last=np.arange(t)[None] == (length[:, None] - 1), length=length)
    # a toy uncertainty: u = feat[0] + a[0] (duck-typed like unisafe_jax.uncertainty.Uncertainty)
    u = types.SimpleNamespace(method="toy", epsilon_hat=0.3, score=lambda f, a: f[:, 0] + a[:, 0])
    return wm, traj, u


def test_rates_match_an_independent_recomputation(tiny):
    from unisafe_jax.world_model import get_feat, img_step, initial_state

    wm, traj, u = tiny
    c, h = 3, 6
    res = exceedance_rates(wm, u, traj, jax.random.PRNGKey(0), context=c, horizon=h)
    assert res["trajectories"] == 5            # the 3-step trajectory is too short for context + 1
    keep = np.asarray(traj.length) >= c + 1
    sub = traj.select(np.nonzero(keep)[0])
    enc = wm.encode(sub, sample=False)
    L = np.asarray(sub.length)
    # imagined with prior means, step by step with img_step (transition k from z_{k-1}, action a_{c+k-2})
    z = initial_state(wm.config, (sub.num,)).replace(stoch=jnp.asarray(enc["stoch"][:, c - 1]),
                                                      deter=jnp.asarray(enc["deter"][:, c - 1]))
    above, valid, above_post = [], [], []
    for k in range(1, h + 1):
        t = c + k - 2
        a = jnp.asarray(sub.action[:, min(t, sub.max_len - 1)])
        f = np.asarray(get_feat(z))
        above.append(f[:, 0] + np.asarray(a)[:, 0] > 0.3)
        above_post.append(enc["feat"][:, min(t, sub.max_len - 1), 0] + np.asarray(a)[:, 0] > 0.3)
        valid.append(t + 1 < L)
        z = img_step(wm.params, wm.config, z, a, jax.random.PRNGKey(k), sample=False)
    above, valid, above_post = map(np.stack, (above, valid, above_post))   # (H, N)
    for k in range(h):
        want = above[k][valid[k]].mean() if valid[k].any() else None
        got = res["imagined_mean"]["per_step"][k]
        assert (got is None and want is None) or got == pytest.approx(want)
        want_p = above_post[k][valid[k]].mean() if valid[k].any() else None
        assert res["posterior"]["per_step"][k] == pytest.approx(want_p)
    assert res["imagined_mean"]["crossed_once"] == pytest.approx(np.mean((above & valid).any(0)))
    assert res["imagined_mean"]["transitions"] == int(valid.sum())
    # every posterior transition of the kept trajectories
    f_all = enc["feat"][:, :-1, 0] + sub.action[:, :-1, 0]
    m = np.arange(sub.max_len - 1)[None] < (L[:, None] - 1)
    assert res["posterior_all"]["overall"] == pytest.approx(np.mean(f_all[m] > 0.3))
    # samples differ from means but are rates in [0, 1]
    assert 0.0 <= res["imagined_sample"]["overall"] <= 1.0
    iv = implied_values(res, 0.95, h, 0.1)
    assert iv["imagined_mean"]["terminal"] <= 1.0 and iv["tolerated_rate_terminal"] > iv["tolerated_rate_bootstrap"]


def test_bad_inputs_raise(tiny):
    wm, traj, u = tiny
    with pytest.raises(ValueError, match="eps_hat"):
        exceedance_rates(wm, types.SimpleNamespace(method="x", epsilon_hat=None, score=u.score), traj,
                         jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="no trajectory"):
        exceedance_rates(wm, u, traj, jax.random.PRNGKey(0), context=20)


def test_policy_rollouts_and_path_values(tiny):
    """imagined_policy: a policy that repeats the start's action equals the open-loop rollout of a
    trajectory whose actions are constant; path_values' l_z-only value of one window by hand."""
    from unisafe_jax.evaluation.exceedance import path_values

    wm, traj, u = tiny
    const = dataclasses.replace(traj, action=np.repeat(traj.action[:, :1], traj.max_len, 1))
    res = exceedance_rates(wm, u, const, jax.random.PRNGKey(0), context=3, horizon=6, policy=lambda f, a0: a0)
    assert res["imagined_policy"] == res["imagined_mean"]
    sub = traj.select(np.array([0]))
    toy = types.SimpleNamespace(method="toy", epsilon_hat=0.3, score_scale=1.0, score=u.score)
    pv = path_values(wm, toy, sub, gamma=0.9, horizon=4, delta=0.1, stride=100, context=1)
    lz = wm.encode(sub)["margin"][0, 1:5]
    v = lz[-1]
    for m in lz[-2::-1]:
        v = 0.1 * m + 0.9 * min(m, v)
    got = pv["l_z"]["future_safe"]
    assert got["windows"] == 1 and got["median"] == pytest.approx(float(v), abs=1e-5)
