"""Training: a tiny model learns the moving dot; checkpoints restore exactly and runs resume; bad
datasets are rejected before anything compiles."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import unisafe_jax.world_model as wm
from tests.world_model import jitted as J
from tests.world_model.conftest import TRAIN
from tests.world_model.synthetic import moving_dot
from unisafe_jax.world_model import sampler


def test_loss_decreases_and_failure_head_learns(trained):
    params, metrics = trained
    hist = metrics["history"]
    assert metrics["train_steps"] == TRAIN.steps
    assert hist[-1]["recon_image"] < 0.2 * hist[0]["recon_image"]
    ev = metrics["eval"]
    # held-out: the failure strip (x < 0.2) is visible in the image
    assert ev["failure_balanced_accuracy"] > 0.85, ev
    assert len(ev["imagination_mse"]) == 10  # T=16, context 5 -> 10 open-loop steps


def test_open_loop_imagination_tracks_the_posterior(cfg, trained, dot_test):
    """Imagining 5 steps with the true actions stays close to the observed frames; the same rollout
    with negated actions or a constant image is far off (the model uses the actions)."""
    params, _ = trained
    te = dot_test
    obs = {"image": jnp.asarray(te.obs["image"])}
    post, _ = J.observe(params, cfg, obs, jnp.asarray(te.action), jnp.asarray(te.is_first), jax.random.PRNGKey(0),
                         sample=False)
    start = jax.tree_util.tree_map(lambda x: x[:, 3], post)
    target = te.obs["image"][:, 4:9] / 255.0
    valid = te.valid_mask()[:, 4:9]

    def err(actions):
        states, _ = J.imagine(params, cfg, start, jax.random.PRNGKey(0), actions=jnp.asarray(actions), sample=False)
        img = np.asarray(J.decode(params, cfg, wm.get_feat(states))["image"])
        return float(((img - target) ** 2).mean((2, 3, 4))[valid].mean()), states

    true_err, states = err(te.action[:, 3:8])
    wrong_err, _ = err(-te.action[:, 3:8])
    blank_err = float(((target - target.mean((0, 1))) ** 2).mean((2, 3, 4))[valid].mean())
    assert true_err < 0.35 * wrong_err, (true_err, wrong_err)
    assert true_err < 0.25 * blank_err, (true_err, blank_err)
    # in latent space: the imagined deter after 1 step is near the posterior's at that step
    d_true = float(jnp.linalg.norm(states.deter[:, 0] - post.deter[:, 4], axis=-1).mean())
    d_other = float(jnp.linalg.norm(post.deter[:, 4] - post.deter[::-1, 4], axis=-1).mean())
    assert d_true < 0.5 * d_other, (d_true, d_other)


def _short(steps):
    return dataclasses.replace(TRAIN, steps=steps)


def test_checkpoint_restore_and_resume(cfg, dot_train, tmp_path):
    key = jax.random.PRNGKey(5)
    full_dir, cut_dir = tmp_path / "full", tmp_path / "cut"
    p_full, m_full = wm.train_world_model(cfg, _short(20), key, dot_train, out_dir=full_dir, progress=False)
    # interrupted run: the host loop stops after one chunk (10 steps, checkpointed) ...
    _, m_cut = wm.train_world_model(cfg, _short(20), key, dot_train, out_dir=cut_dir, progress=False, stop_after=1)
    assert m_cut["train_steps"] == 10
    # ... and a restart continues from step 10
    p_res, m_res = wm.train_world_model(cfg, _short(20), key, dot_train, out_dir=cut_dir, progress=False)
    assert m_res["resumed_from"] == 10 and m_res["train_steps"] == 20
    for a, b in zip(jax.tree_util.tree_leaves(p_full), jax.tree_util.tree_leaves(p_res)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert m_res["history"][-1]["loss"] == m_full["history"][-1]["loss"]
    rows = [json.loads(line) for line in (cut_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [10, 20]
    # save -> restore gives identical params and an identical next loss
    p_loaded, config2 = wm.load_world_model(full_dir)
    assert config2 == cfg
    for a, b in zip(jax.tree_util.tree_leaves(p_full), jax.tree_util.tree_leaves(p_loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    data = sampler.device_dataset(cfg, dot_train)
    batch = sampler.sample_windows(data, sampler.valid_starts(dot_train.length), jax.random.PRNGKey(0), 4, 8)
    w = jnp.ones(2)
    l1, _ = J.loss(p_full, cfg, batch, jax.random.PRNGKey(3), w)
    l2, _ = J.loss(p_loaded, cfg, batch, jax.random.PRNGKey(3), w)
    assert float(l1) == float(l2)
    # training is already complete: a rerun trains nothing and returns the same params
    p_again, m_again = wm.train_world_model(cfg, _short(20), key, dot_train, out_dir=full_dir, progress=False)
    assert m_again["resumed_from"] == 20 and m_again["history"][-1]["step"] == 20
    # a different config in the same directory is refused
    with pytest.raises(ValueError, match="different world-model config"):
        wm.train_world_model(dataclasses.replace(cfg, deter=16), _short(20), key, dot_train, out_dir=full_dir,
                             progress=False)


def test_window_sampler_respects_episode_ends(dot_train):
    data = sampler.device_dataset(
        wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(dot_train), 2), dot_train)
    starts = sampler.valid_starts(dot_train.length)
    assert starts.shape[0] == dot_train.num_steps
    b = sampler.sample_windows(data, starts, jax.random.PRNGKey(0), 256, 8)
    mask = np.asarray(b["mask"])
    assert mask[:, 0].all() and (np.diff(mask, axis=1) <= 0).all()  # valid prefix, then padding
    assert (np.asarray(b["label"])[mask > 0] != 0).all() and (np.asarray(b["label"])[mask == 0] == 0).all()
    assert (np.asarray(b["action"])[mask == 0] == 0).all()
    assert np.asarray(b["is_first"])[:, 0].all() and not np.asarray(b["is_first"])[:, 1:].any()
    # windows begin mid-episode too
    img = np.asarray(b["obs"]["image"])[:, 0]
    assert not all((img[i] == dot_train.obs["image"][:, 0]).all((1, 2, 3)).any() for i in range(len(img)))


def test_failure_lead_labels_the_steps_before_a_failure_by_hand(cfg, dot_train):
    """failure_lead = k marks the k valid steps before each failure label of the same trajectory (the
    authors' k = 3); padding stays 0, other trajectories and the recorded labels are untouched; the
    device dataset and the class weights train on these targets."""
    from unisafe_jax.data.trajectories import Trajectories
    from unisafe_jax.world_model.model import failure_class_weights

    label = np.array([[1, 1, 1, 1, -1, -1, 0, 0],        # length 6, fails at 4
                      [1, -1, 1, 1, 1, 1, 1, 1],         # length 8, one failure step at 1
                      [1, 1, 1, 1, 1, 0, 0, 0]], np.int8)  # length 5, never fails
    length = np.array([6, 8, 5], np.int32)
    n, t = label.shape
    traj = Trajectories(obs={"image": np.zeros((n, t, 16, 16, 3), np.uint8)}, action=np.zeros((n, t, 2), np.float32),
                        label=label, state=np.zeros((n, t, 2), np.float32),
                        is_first=np.arange(t)[None].repeat(n, 0) == 0, is_last=np.arange(t)[None] == (length[:, None] - 1),
                        length=length)
    lead = lambda k: sampler.failure_targets(dataclasses.replace(cfg, failure_lead=k), traj)
    np.testing.assert_array_equal(lead(0), label)
    np.testing.assert_array_equal(lead(2), [[1, 1, -1, -1, -1, -1, 0, 0],
                                            [-1, -1, 1, 1, 1, 1, 1, 1],
                                            [1, 1, 1, 1, 1, 0, 0, 0]])
    np.testing.assert_array_equal(lead(10)[0], [-1, -1, -1, -1, -1, -1, 0, 0])
    assert (traj.label == label).all()                                   # not modified in place
    c3 = dataclasses.replace(cfg, failure_lead=3)
    assert (sampler.failure_targets(c3, dot_train) != dot_train.label).any()       # the dot data do change
    np.testing.assert_array_equal(np.asarray(sampler.device_dataset(c3, dot_train)["label"]),
                                  sampler.failure_targets(c3, dot_train))
    w0 = failure_class_weights(cfg, lead(0), traj.valid_mask())
    w3 = failure_class_weights(cfg, lead(3), traj.valid_mask())
    assert w3[0] < w0[0]                                                 # more failure targets, less weight each
    with pytest.raises(ValueError, match="failure_lead"):
        dataclasses.replace(cfg, failure_lead=-1)


def test_bad_datasets_are_rejected(cfg, dot_train):
    key = jax.random.PRNGKey(0)
    big = moving_dot(4, t=16, size=32)
    with pytest.raises(ValueError, match=r"obs\['image'\].*\(32, 32, 3\).*expects \(16, 16, 3\)"):
        wm.train_world_model(cfg, _short(10), key, big, progress=False)
    vec = moving_dot(4, t=16, vector=True)
    vcfg = wm.world_model_preset("smoke", wm.obs_spec_from_trajectories(vec), 2)
    bad = dict(vec.obs)
    bad["proprio"] = bad["proprio"].copy()
    bad["proprio"][1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"proprio.*NaN"):
        wm.train_world_model(vcfg, _short(10), key, dataclasses.replace(vec, obs=bad), progress=False)
    act = dot_train.action.copy()
    act[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="action contains NaN"):
        wm.encode_trajectories(None, cfg, dataclasses.replace(dot_train, action=act), 8, key)
    with pytest.raises(ValueError, match="action dim 3"):
        wm.train_world_model(cfg, _short(10), key, dataclasses.replace(dot_train, action=np.zeros(
            dot_train.action.shape[:2] + (3,), np.float32)), progress=False)
    with pytest.raises(ValueError, match="missing"):
        wm.train_world_model(vcfg, _short(10), key, dot_train, progress=False)
    with pytest.raises(ValueError, match=r"dataset: no trajectories \(an empty split\?\)"):
        wm.train_world_model(cfg, _short(10), key, dot_train.select(np.array([], int)), progress=False)
    chw = dict(dot_train.obs, image=np.ascontiguousarray(np.moveaxis(dot_train.obs["image"], -1, 2)))
    with pytest.raises(ValueError, match=r"must be \(N, T, H, W, 3\) uint8, got \(64, 16, 3, 16, 16\) \(channels first"):
        wm.train_world_model(cfg, _short(10), key, dataclasses.replace(dot_train, obs=chw), progress=False)


@pytest.mark.parametrize("kernel", [4, 2])
def test_scan_chunk_matches_host_loop(cfg, dot_train, kernel):
    """The lax.scan chunk (GPU default; quick's on the CPU) and the host loop of jitted steps (CPU
    default) agree, with 4x4 convolutions and with the quick preset's kernel-2 ones (PatchConv matmuls)."""
    cfg = dataclasses.replace(cfg, cnn_kernel=kernel)
    key = jax.random.PRNGKey(7)
    runs = {}
    for mode in ("scan", "loop"):
        tc = dataclasses.replace(TRAIN, steps=10, scan_chunk=mode)
        runs[mode] = wm.train_world_model(cfg, tc, key, dot_train, progress=False)
    for a, b in zip(jax.tree_util.tree_leaves(runs["scan"][0]), jax.tree_util.tree_leaves(runs["loop"][0])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(runs["scan"][1]["history"][-1]["loss"], runs["loop"][1]["history"][-1]["loss"],
                               rtol=1e-4)


def test_vmapped_seeds_match_separate_runs(cfg, dot_train):
    """fit_seeds trains S world models in one vmapped step; each equals its own single run (same key,
    same data) up to floating-point reassociation -- also when the seeds' datasets differ in their
    numbers of trajectories, steps and valid steps (zero-padded; the window sampler draws only from
    each seed's own starts)."""
    tc = dataclasses.replace(TRAIN, steps=10)
    datasets = [dot_train, moving_dot(48, t=12, seed=5)]
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    models = wm.fit_seeds(cfg, tc, keys, datasets, progress=False)
    assert len(models) == 2 and models[0].metrics["seeds"] == 2
    for i, (k, d) in enumerate(zip(keys, datasets)):
        single, _ = wm.train_world_model(cfg, tc, k, d, progress=False)
        for a, b in zip(jax.tree_util.tree_leaves(models[i].params), jax.tree_util.tree_leaves(single)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-3, atol=2e-4)
    # the two seeds really differ
    a0, a1 = (jax.tree_util.tree_leaves(m.params)[0] for m in models)
    assert not np.allclose(np.asarray(a0), np.asarray(a1))


def test_padded_starts_sample_only_valid_steps():
    from unisafe_jax.world_model.sampler import sample_windows, valid_starts

    length = np.array([3, 5])
    s = valid_starts(length, pad_to=12)
    assert s.shape == (12, 2) and np.array_equal(np.asarray(s[8:]), np.repeat(np.asarray(s[:1]), 4, 0))
    data = {"obs": {"x": jnp.arange(10.0).reshape(2, 5, 1)}, "action": jnp.zeros((2, 5, 1)),
            "label": jnp.ones((2, 5), jnp.int8), "length": jnp.asarray(length), "num_starts": jnp.int32(2)}
    b = sample_windows(data, s, jax.random.PRNGKey(0), 256, 1)
    firsts = set(np.asarray(b["obs"]["x"])[:, 0, 0].tolist())
    assert firsts == {0.0, 1.0}          # only the first two starts (trajectory 0, steps 0 and 1)
    with pytest.raises(ValueError, match="pad_to"):
        valid_starts(length, pad_to=4)


def test_learning_curve_scores_the_models_single_runs_give(cfg, dot_train, tmp_path):
    """The model a curve scores at milestone m is the model of one uninterrupted m-step run (an
    independent reference); rows already measured are kept and not retrained; a workdir past a
    milestone is refused rather than scored at the wrong step."""
    key = jax.random.PRNGKey(6)
    ref, _ = wm.train_world_model(cfg, _short(20), key, dot_train, out_dir=tmp_path / "ref", progress=False)
    seen, rows_cb = [], []

    def evaluate(model, step):
        seen.append(step)
        return {"leaf": np.asarray(jax.tree_util.tree_leaves(model.params)[0]).copy(),
                "steps_trained": model.metrics["train_steps"]}

    rows = wm.learning_curve(cfg, _short(0), key, dot_train, [10, 20], evaluate, workdir=tmp_path / "c",
                             progress=False, on_row=rows_cb.append)
    assert [r["step"] for r in rows] == [10, 20] and seen == [10, 20] and rows_cb == rows
    assert [r["steps_trained"] for r in rows] == [10, 20]
    assert rows[1]["train_seconds"] >= rows[0]["train_seconds"] > 0
    np.testing.assert_array_equal(rows[1]["leaf"], np.asarray(jax.tree_util.tree_leaves(ref)[0]))
    assert not np.array_equal(rows[0]["leaf"], rows[1]["leaf"])
    # a resumed curve: the measured rows come back untouched, only the new milestone trains
    more = wm.learning_curve(cfg, _short(0), key, dot_train, [10, 20, 30], evaluate, workdir=tmp_path / "c",
                             progress=False, done={10: rows[0], 20: rows[1]})
    assert seen == [10, 20, 30] and more[:2] == rows[:2] and more[2]["steps_trained"] == 30
    with pytest.raises(ValueError, match="past the milestone"):
        wm.learning_curve(cfg, _short(0), key, dot_train, [20], evaluate, workdir=tmp_path / "c", progress=False)
    for bad in ([], [10, 10], [0, 10]):
        with pytest.raises(ValueError, match="strictly increasing"):
            wm.learning_curve(cfg, _short(0), key, dot_train, bad, evaluate, workdir=tmp_path / "d")
    with pytest.raises(ValueError, match="needs a workdir"):
        wm.learning_curve(cfg, _short(0), key, dot_train, [10], evaluate, workdir=None)
