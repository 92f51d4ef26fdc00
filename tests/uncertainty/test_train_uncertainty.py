"""experiments.train_uncertainty end to end on synthetic precomputed latents (smoke preset)."""

import numpy as np
import pytest

from experiments import train_uncertainty as tu
from unisafe_jax.io import read_json
from unisafe_jax.uncertainty import calibrate_threshold, load_uncertainty
from unisafe_jax.uncertainty.api import uncertainty_preset
from unisafe_jax.uncertainty.encoded import EncodedSplit, encode_dataset, save_encoded


def _split(rng, n, t, ood=False):
    length = rng.integers(t // 2, t + 1, n).astype(np.int32)
    y = np.cumsum(rng.normal(0, 0.05, (n, t)), 1) + rng.uniform(-0.3, 0.3, (n, 1))
    y = np.clip(y, -0.55, 0.55)
    if ood:  # drift into the band |y| > 0.6 in the second half
        y = y + np.linspace(0, 1.2, t)[None]
    state = np.stack([np.zeros_like(y), y, np.zeros_like(y)], -1).astype(np.float32)
    action = np.eye(3, dtype=np.float32)[rng.integers(0, 3, (n, t))]
    deter = np.stack([np.tanh(y), np.tanh(2 * y), y ** 2, np.cos(3 * y)], -1).astype(np.float32)
    feat = np.concatenate([rng.normal(0, 0.1, (n, t, 2)).astype(np.float32), deter], -1)
    return EncodedSplit(feat=feat, deter=deter, action=action, length=length, state=state, env="dubins_test")


@pytest.fixture(scope="module")
def latents(tmp_path_factory):
    rng = np.random.default_rng(0)
    lat = {"train": _split(rng, 60, 12), "calibration": _split(rng, 40, 12), "id_eval": _split(rng, 10, 12),
           "ood_eval": _split(rng, 20, 12, True)}
    path = tmp_path_factory.mktemp("lat") / "latents.npz"
    save_encoded(path, lat)
    return path


@pytest.fixture(scope="module")
def latents_no_id_eval(tmp_path_factory):
    rng = np.random.default_rng(0)
    lat = {"train": _split(rng, 60, 12), "calibration": _split(rng, 40, 12)}
    path = tmp_path_factory.mktemp("lat2") / "latents.npz"
    save_encoded(path, lat)
    return path


@pytest.mark.parametrize("method", ["jrd", "density_za"])
def test_pipeline(latents, tmp_path, method):
    out = tmp_path / method
    res = tu.main(["--latents", str(latents), "--method", method, "--preset", "smoke", "--out", str(out),
                   "--no-progress", "--alpha-cal", "0.1", "--alpha-trans", "0.1"]
                  + (["--min-logvar", "-6"] if method == "jrd" else []))
    info = read_json(out / "uncertainty.json")
    assert info["method"] == method and np.isfinite(info["epsilon_hat"])
    # every calibration trajectory calibrates (the paper's N); ID false positives come from id_eval/
    assert info["calibration"]["num_trajectories"] == 40 and info["calibration_trajectories"] == 40
    assert info["id_eval"]["source"] == "id_eval split" and info["id_eval"]["num_trajectories"] == 10
    with np.load(out / "scores.npz") as f:
        cal, lens, idx = f["calibration_scores"], f["calibration_lengths"], f["cal_idx"]
        id_scores = f["id_eval_scores"]
    eps, _ = calibrate_threshold(cal[idx], lens[idx], 0.1, 0.1)
    assert eps == pytest.approx(info["epsilon_hat"])
    ids = id_scores[np.isfinite(id_scores)]
    assert info["id_eval"]["fpr_id"] == pytest.approx(float(np.mean(ids > eps)))
    # the score scale is the robust spread of the calibration scores, recorded for the reachability margin
    from unisafe_jax.reachability.bellman import score_scale
    c = cal[idx]
    assert info["score_scale"] == pytest.approx(score_scale(c[np.isfinite(c)])) and info["score_scale"] > 0
    ood = info["ood_eval"]
    assert ood["num_entering"] > 0 and 0.0 <= ood["auroc_ood"] <= 1.0 and 0.0 <= ood["fpr_id"] <= 1.0
    if method == "jrd":
        assert info["config"]["num_members"] == 10  # Dubins default K
        loaded = load_uncertainty(out)
        z = np.zeros((3, 6), np.float32)
        u_all = loaded["fn_all_actions"](z, np.eye(3, dtype=np.float32))
        np.testing.assert_allclose(loaded["fn"](z, np.eye(3, dtype=np.float32)), np.diag(np.asarray(u_all)),
                                   rtol=1e-5)
        # the padded-bf16 inference form of the saved ensemble scores like float32
        from unisafe_jax.uncertainty import load_uncertainty_params, uncertainty_pure
        slow, fast = load_uncertainty_params(out), load_uncertainty_params(out, fast=True)
        assert fast["config"].compute_dtype == "bfloat16" and fast["config"].pad_multiple == 64
        assert fast["epsilon_hat"] == slow["epsilon_hat"]
        zz = np.random.default_rng(1).normal(size=(64, 6)).astype(np.float32)
        aa = np.eye(3, dtype=np.float32)[np.arange(64) % 3]
        u32 = np.asarray(uncertainty_pure(method, slow["config"])(slow["params"], zz, aa))
        u16 = np.asarray(uncertainty_pure(method, fast["config"])(fast["params"], zz, aa))
        assert np.median(np.abs(u16 - u32)) < 0.1
        # --min-logvar reaches the ensemble: recorded, and no member predicts below the floor
        from unisafe_jax.uncertainty.ensemble import ensemble_apply_std
        assert info["config"]["min_logvar"] == -6.0 and slow["config"].min_logvar == -6.0
        xx = np.concatenate([zz, aa], -1)
        _, logvar = ensemble_apply_std(slow["params"], slow["config"], xx)
        assert float(np.min(logvar)) >= -6.0


@pytest.mark.parametrize("extra", [["--imagined-horizon", "1"], ["--imagined-horizon", "5"],
                                   ["--imagined-horizon", "5", "--world-model", "WM", "--method", "density_z"]])
def test_imagined_horizon_arguments_are_checked(latents, tmp_path, extra):
    """H = 1 is rejected; H >= 2 needs the world model (latents alone cannot be imagined) and an
    ensemble method."""
    with pytest.raises(SystemExit):
        tu.main(["--latents", str(latents), "--method", "pairwise_cs", "--preset", "smoke",
                 "--out", str(tmp_path / "u")] + extra)   # a later --method overrides the first
    assert not (tmp_path / "u" / "uncertainty.json").exists()


@pytest.mark.parametrize("extra", [["--min-logvar", "2"], ["--min-logvar", "nan"],
                                   ["--min-logvar", "-4", "--method", "density_z"]])
def test_min_logvar_is_checked_before_any_work(latents, tmp_path, extra):
    """A floor at or above the ceiling (or nan), or one for a method without an ensemble, is a usage
    error raised before the output directory is created."""
    with pytest.raises(SystemExit):
        tu.main(["--latents", str(latents), "--method", "jrd", "--preset", "smoke",
                 "--out", str(tmp_path / "u")] + extra)
    assert not (tmp_path / "u").exists()


def test_without_id_eval_a_fraction_of_calibration_is_held_out(latents_no_id_eval, tmp_path):
    tu.main(["--latents", str(latents_no_id_eval), "--method", "total", "--preset", "smoke",
             "--out", str(tmp_path / "u"), "--no-progress", "--alpha-cal", "0.1", "--alpha-trans", "0.1"])
    info = read_json(tmp_path / "u" / "uncertainty.json")
    assert info["calibration"]["num_trajectories"] == 32       # 40 minus 20% held out, recorded as such
    assert "held out of calibration" in info["id_eval"]["source"] and info["id_eval"]["num_trajectories"] == 8


def test_calibration_latents_are_posterior_means(monkeypatch, tmp_path):
    """The filter scores posterior means, so calibration must too: every split but train is encoded
    with sample=False, train too unless --sample-posterior."""
    import unisafe_jax.world_model as wm
    from unisafe_jax.data.dubins import make_dubins_dataset
    from unisafe_jax.data.trajectories import save_trajectories
    from unisafe_jax.groundtruth.grid import solve_dubins

    calls = []

    def fake_encode(params, config, traj, batch_size, key, sample=True):
        calls.append((traj.meta["split"], sample))
        return {"feat": np.zeros((traj.num, traj.max_len, 2), np.float32),
                "deter": np.zeros((traj.num, traj.max_len, 1), np.float32)}

    monkeypatch.setattr(wm, "encode_trajectories", fake_encode)
    splits = make_dubins_dataset("obstacle", 2, 1, 2, image_size=16, gt=solve_dubins("obstacle", (9, 9, 9)),
                                 max_len=6, num_id_eval=1)
    assert set(splits) == {"train", "calibration", "id_eval"}
    for name, traj in splits.items():
        save_trajectories(tmp_path / "d" / name, traj)
    import jax

    from unisafe_jax.world_model import WorldModel
    fake_wm = WorldModel(config=None, params=None)
    for train_sample in (False, True):
        calls.clear()
        encode_dataset(fake_wm, tmp_path / "d", jax.random.PRNGKey(0),
                       uncertainty_preset("smoke", sample_posterior=train_sample))
        assert calls == [("train", train_sample), ("calibration", False), ("id_eval", False)]
