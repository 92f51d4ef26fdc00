"""The value's threshold on imagined ID rollouts: which steps and actions each window scores (against the
actions' own indices), the first two transitions' latents (against the posterior and one independent
``img_step``), and the conformal quantile over windows."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unisafe_jax import world_model as wm
from unisafe_jax.data.trajectories import Trajectories
from unisafe_jax.uncertainty.conformal import calibrate_threshold
from unisafe_jax.uncertainty.imagined_calibration import calibrate_on_imagination, imagined_window_scores


@dataclasses.dataclass
class ActionIndex:
    """u = the time index encoded in the action: tells which a_t a transition was scored with."""
    epsilon_hat: float = 1.0

    def score(self, feat, action):
        return np.asarray(action)[:, 1] * 100.0


@dataclasses.dataclass
class FeatSum:
    """u = the sum of the latent features: tells which latent a transition was scored from."""
    epsilon_hat: float = 1.0

    def score(self, feat, action):
        return np.asarray(feat).sum(-1)


@pytest.fixture(scope="module")
def tiny():
    cfg = wm.world_model_preset("smoke", (("image", (32, 32, 3), "uint8"),), 2)
    model = wm.WorldModel(cfg, wm.init_world_model(cfg, jax.random.PRNGKey(0)))
    n, t = 3, 14
    rng = np.random.default_rng(0)
    length = np.array([14, 9, 5], np.int32)
    ii, tt = np.meshgrid(np.arange(n), np.arange(t), indexing="ij")
    action = np.stack([ii, tt], -1).astype(np.float32) / 100.0          # a[i, t] = (i, t) / 100
    valid = np.arange(t)[None] < length[:, None]
    action = np.where(valid[..., None], action, 0.0).astype(np.float32)
    traj = Trajectories(obs={"image": rng.integers(0, 255, (n, t, 32, 32, 3), dtype=np.uint8)}, action=action,
                        label=np.where(valid, 1, 0).astype(np.int8), state=np.zeros((n, t, 3), np.float32),
                        is_first=np.arange(t)[None].repeat(n, 0) == 0,
                        is_last=np.arange(t)[None] == (length[:, None] - 1), length=length)
    return model, traj


def test_windows_score_the_trajectories_own_actions_inside_them(tiny):
    model, traj = tiny
    scores, lengths = imagined_window_scores(model, ActionIndex(), traj, context=2, horizon=4, stride=3)
    # starts t0 = 2, 5, 8, 11 (longest 14); window of trajectory i counts min(4, length_i - t0) > 0 transitions
    want = [(i, t0, min(4, int(L) - t0)) for t0 in (2, 5, 8, 11) for i, L in enumerate(traj.length) if L - t0 >= 1]
    assert lengths.tolist() == [k for _, _, k in want]
    for row, (i, t0, k) in zip(scores, want):
        np.testing.assert_allclose(row[:k], np.arange(t0 - 1, t0 - 1 + k), atol=1e-4)    # a_{t0-1+k}
        assert np.isnan(row[k:]).all()


def test_first_transitions_start_from_the_posterior_and_follow_the_prior(tiny):
    model, traj = tiny
    scores, lengths = imagined_window_scores(model, FeatSum(), traj, context=3, horizon=2, stride=100)
    enc = model.encode(traj, sample=False)
    feat = np.asarray(enc["feat"])
    np.testing.assert_allclose(scores[:, 0], feat[:, 2].sum(-1), rtol=1e-5, atol=1e-4)   # z_0: the posterior at t0 - 1
    start = wm.initial_state(model.config, (traj.num,)).replace(stoch=jnp.asarray(enc["stoch"][:, 2]),
                                                                deter=jnp.asarray(enc["deter"][:, 2]))
    nxt = wm.img_step(model.params, model.config, start, jnp.asarray(traj.action[:, 2]), jax.random.PRNGKey(5),
                      sample=False)
    np.testing.assert_allclose(scores[:, 1], np.asarray(wm.get_feat(nxt)).sum(-1), rtol=1e-4, atol=1e-3)


def test_calibration_is_the_conformal_quantile_of_the_windows(tiny):
    model, traj = tiny
    u = FeatSum(epsilon_hat=0.5)
    kw = dict(context=2, horizon=4, stride=2)
    eps, rep = calibrate_on_imagination(model, u, traj, 0.25, 0.2, **kw)
    scores, lengths = imagined_window_scores(model, u, traj, **kw)
    assert eps == pytest.approx(calibrate_threshold(scores, lengths, 0.25, 0.2)[0])
    assert rep["windows"] == len(lengths) and rep["posterior_epsilon_hat"] == 0.5
    # by hand: per window the ceil(0.75 n)-th smallest score, then the ceil(0.8 (M + 1))-th smallest of those
    q = np.sort([np.sort(r[:n])[int(np.ceil(0.75 * n)) - 1] for r, n in zip(scores, lengths)])
    assert eps == pytest.approx(q[int(np.ceil(0.8 * (len(q) + 1))) - 1])


def test_bad_settings_are_named(tiny):
    model, traj = tiny
    with pytest.raises(ValueError, match="context, horizon and stride must be >= 1"):
        imagined_window_scores(model, FeatSum(), traj, stride=0)
    with pytest.raises(ValueError, match="no trajectory has more than context = 20 steps"):
        imagined_window_scores(model, FeatSum(), traj, context=20)


def test_score_in_batches_keeps_the_leading_shape_across_batch_edges():
    from unisafe_jax.uncertainty.interface import score_in_batches

    feat = np.random.default_rng(1).normal(size=(2, 7, 5)).astype(np.float32)
    out = score_in_batches(FeatSum(), feat, np.zeros((2, 7, 2), np.float32), batch=3)   # 14 rows: 3 + 3 + ... + 2
    assert out.shape == (2, 7) and out.dtype == np.float32
    np.testing.assert_allclose(out, feat.sum(-1), rtol=1e-6)
