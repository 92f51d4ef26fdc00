"""The three Dubins experiments end to end at the ``smoke`` preset: files, keys, rates in [0, 1].

Numbers are not asserted at smoke scale (tiny data, a few training steps); the stage cache is
checked by running the ablation in the obstacle run's directory (its N = 2 stages are reused).
"""

import dataclasses
import json

import numpy as np
import pytest

from experiments import _dubins_pipeline as P
from experiments import _dubins_tables as T
from unisafe_jax.io import read_json


@pytest.fixture(scope="module")
def obstacle_run(tmp_path_factory):
    from experiments import dubins_obstacle

    out = tmp_path_factory.mktemp("dubins")
    # the Python API, in this process: no argv, no subprocess
    return out, dubins_obstacle.experiment(P.SIZES["smoke"], out, seeds=[0])


def _common_checks(out, results):
    for f in ("results.json", "results.md"):
        assert (out / f).exists(), f
    on_disk = json.loads((out / "results.json").read_text())
    for k in ("per_seed", "summary", "stage_seconds", "device", "paper", "seeds"):
        assert k in on_disk, k
    assert T.check_rates(on_disk) == []
    assert all(v >= 0 for v in on_disk["stage_seconds"].values())


def test_obstacle_smoke(obstacle_run):
    out, res = obstacle_run
    _common_checks(out, res)
    for v in ("latentsafe", "unisafe"):
        row = res["per_seed"][v][0]
        for k in ("fpr", "precision", "balanced_accuracy", "safe_total", "safe_challenging", "tpr", "tnr"):
            assert k in row
        assert 0.0 <= row["balanced_accuracy"] <= 1.0 and 0.0 <= row["safe_total"] <= 1.0
        es = row["error_sources"]
        assert es["fpr_inside"] + es["fpr_outside"] == pytest.approx(row["fpr"])
    ls, uni = res["per_seed"]["latentsafe"][0], res["per_seed"]["unisafe"][0]
    assert ls["permitted"]["balanced_accuracy"] == ls["balanced_accuracy"]    # LatentSafe's filter checks no u
    assert uni["permitted"]["fpr"] <= uni["fpr"] and uni["permitted"]["tpr"] <= uni["tpr"]
    assert "flagged" in uni["error_sources"]["inside"]
    assert np.isfinite(res["epsilon_hat"][0])
    for png in ("value_slices.png", "uncertainty_heatmaps.png", "calibration_histogram.png"):
        assert (out / png).stat().st_size > 1000, png
    assert "UNISafe" in (out / "results.md").read_text()


def _stable(tree, path=""):
    """results.json without what may differ between two runs of one seed: wall-clock times
    (``*_seconds``) and the device line."""
    if isinstance(tree, dict):
        return {k: _stable(v, f"{path}/{k}") for k, v in tree.items() if not (k.endswith("seconds") or k == "device")}
    if isinstance(tree, list):
        return [_stable(v, path) for v in tree]
    return tree


def test_same_seed_gives_identical_results(obstacle_run, tmp_path):
    """Determinism: the whole obstacle pipeline run again with the same seed, from nothing (a fresh
    directory, no cached stage), writes the same results.json (timings aside), float for float."""
    from experiments import dubins_obstacle

    _, first = obstacle_run
    second = dubins_obstacle.experiment(P.SIZES["smoke"], tmp_path / "again", seeds=[0])
    from unisafe_jax.io import to_jsonable

    a = _stable(json.loads(json.dumps(to_jsonable(first))))
    b = _stable(json.loads((tmp_path / "again" / "results.json").read_text()))
    assert a == b
    assert a["per_seed"]["unisafe"][0]["balanced_accuracy"] == second["per_seed"]["unisafe"][0]["balanced_accuracy"]


def test_evaluation_shares_what_does_not_depend_on_the_value(obstacle_run, tmp_path):
    """L.evaluate with a ``shared`` dict gives both methods of a seed what it gives each alone, and a
    world model with other weights is not served the first one's latents."""
    import jax

    from experiments import _dubins_loop as L

    out, _ = obstacle_run
    sizes = P.SIZES["smoke"]
    pipe = P.Pipeline(out, sizes)                     # every stage cached by the fixture's run
    gt_rec = pipe.groundtruth("obstacle")
    gt = pipe.obj(gt_rec)
    data = pipe.dataset("obstacle", gt_rec, 0)
    wm_rec = pipe.world_models([data], [0])[0]
    uq_rec = pipe.uncertainty(wm_rec, data, P.uq_method_for("smoke", None), 0)
    wm, u = pipe.obj(wm_rec), pipe.obj(uq_rec)
    values = {v: pipe.obj(pipe.reachability(wm_rec, data, v, 0, "obstacle", uq=uq_rec if v == "unisafe" else None))
              for v in ("latentsafe", "unisafe")}
    assert all(pipe.records[k]["cached"] for k in pipe.records)

    def run(name, model, value, shared=None):
        res = L.evaluate(tmp_path, name, gt, model, value, "obstacle", sizes, 0, uncertainty=u, shared=shared)
        return json.dumps(_stable(res), sort_keys=True)   # NaN-safe equality (a smoke precision may be NaN)

    shared = {}
    for v, value in values.items():
        assert run(f"{v}_shared", wm, value, shared) == run(f"{v}_alone", wm, value)
    assert {k[0][0] for k in shared} == {"feat", "lz", "gt_v", "margin", "u", "starts", "challenging"}
    other = dataclasses.replace(wm, params=jax.tree_util.tree_map(lambda x: 0.5 * x, wm.params))
    assert run("other_shared", other, values["latentsafe"], shared) == run("other_alone", other, values["latentsafe"])
    first, again = (np.load(tmp_path / f"eval_{n}.npz")["margin"] for n in ("latentsafe_alone", "other_shared"))
    assert not np.allclose(first, again)              # the check above could tell a stale latent


def test_ablation_smoke_reuses_cached_stages(obstacle_run):
    from experiments import dubins_ablation

    out, _ = obstacle_run
    res = dubins_ablation.main(["--preset", "smoke", "--out", str(out)])
    _common_checks(out, res)
    for n in ("0", "2"):
        row = res["per_seed"][n][0]
        for k in ("safe_pct", "unsafe_pct", "failure_pct", "latentsafe_bacc", "unisafe_bacc"):
            assert k in row
        assert 0.0 <= row["failure_pct"] <= 100.0
        # the head's balanced accuracy is reported exactly where the held-out split has a failure to score
        assert (row["held_failure_steps"] == 0) == (not np.isfinite(row["failure_classifier_bacc"]))
    md = (out / "results.md").read_text()
    assert (out / "ablation.png").stat().st_size > 1000
    assert "Failure classifier (B.Acc.)" in md and "FPR (UNISafe)" in md
    if res["per_seed"]["0"][0]["held_failure_steps"] == 0:     # no random trajectory, no failure step to score
        assert "| Failure classifier (B.Acc.) (ours) | – |" in md
    # the N = 2 world model is the obstacle run's (same configuration, same stage directory)
    wm = [k for k in res["stage_seconds"] if k.startswith("world_model_") and k.endswith("_r2_s0")]
    assert wm, res["stage_seconds"]
    assert json.loads((out / "stages" / wm[0] / "stage.json").read_text())["complete"]


def test_ood_only_smoke(tmp_path):
    from experiments import dubins_ood_only

    res = dubins_ood_only.main(["--preset", "smoke", "--out", str(tmp_path),
                                "--methods", "jrd,jrd_minus_0.3,pairwise_cs"])
    _common_checks(tmp_path, res)
    assert set(res["per_seed"]) == {"jrd", "jrd_minus_0.3", "pairwise_cs"}   # "total": tests/uncertainty
    e = res["epsilon_first_seed"]
    assert e["jrd_minus_0.3"] == pytest.approx(e["jrd"] - 0.3)
    # the drift diagnostic on the same stages: one share per imagined step, all in [0, 1]
    from experiments import imagination_drift

    st = tmp_path / "stages"
    wm = next(d for d in st.glob("world_model_dataset_ood_only_*") if "ens" not in d.name)
    # the OOD-only data never enter the bands: no failure step, by design -- a note, not a warning
    head = json.loads((wm / "world_model.json").read_text())["failure_head"]
    assert head["train_failure_steps"] == head["held_failure_steps"] == 0
    assert head["warnings"] == [] and "OOD only" in head["note"]
    uq = sorted(st.glob(f"uncertainty_*_{wm.name}"))
    data = next(st.glob("dataset_ood_only_*"))
    drift = imagination_drift.main(["--world-model", str(wm), "--data", str(data), "--preset", "smoke",
                                    "--out", str(tmp_path / "drift"), "--uncertainty", *map(str, uq)])
    assert len(drift["runs"]) == len(uq) == 2
    for row in drift["runs"].values():
        shares = row["imagined_above_eps_by_step"] + [row["posterior_above_eps"]]
        assert len(shares) == 4 and all(0.0 <= x <= 1.0 for x in shares)
    # where the misses lie: inside the bands + outside them = the FPR, each share in [0, 1]
    for name, runs in res["per_seed"].items():
        es = runs[0]["error_sources"]
        assert es["fpr_inside"] + es["fpr_outside"] == pytest.approx(runs[0]["fpr"])
        assert 0.0 <= es["inside"]["flagged"] <= 1.0 and es["inside"]["num"] > 0
        # the permitted set is inside {max_a Q >= 0}: it can only call fewer states safe
        assert runs[0]["permitted"]["fpr"] <= runs[0]["fpr"] + 1e-12
        assert runs[0]["permitted"]["tpr"] <= runs[0]["recall"] + 1e-12
        assert 0.0 <= es["flag_monitor"]["balanced_accuracy"] <= 1.0
    assert "Where the misses lie" in (tmp_path / "results.md").read_text()
    # --value-epsilon imagined on the same stages: only the value is retrained, with its own threshold
    import shutil

    run = tmp_path / "imagined"
    shutil.copytree(tmp_path, run, ignore=shutil.ignore_patterns("imagined", "drift"))
    res2 = dubins_ood_only.main(["--preset", "smoke", "--out", str(run), "--methods", "pairwise_cs",
                                 "--value-epsilon", "imagined"])
    r2 = res2["per_seed"]["pairwise_cs"][0]
    assert res2["value_epsilon"] == "imagined" and np.isfinite(r2["value_epsilon"])
    assert r2["epsilon"] == pytest.approx(e["pairwise_cs"])           # the evaluation keeps eps_hat
    assert any(d.name.startswith("reach_unisafe_epsimg_") for d in (run / "stages").iterdir())
    assert "imagined ID rollouts" in (run / "results.md").read_text()


def test_unknown_uq_method_is_rejected(tmp_path):
    from experiments import dubins_obstacle

    with pytest.raises(SystemExit):
        dubins_obstacle.main(["--preset", "smoke", "--out", str(tmp_path), "--uq-method", "entropy"])
    assert not (tmp_path / "results.json").exists()


def test_unknown_method_is_rejected(tmp_path):
    from experiments import dubins_ood_only

    with pytest.raises(SystemExit):
        dubins_ood_only.main(["--preset", "smoke", "--out", str(tmp_path), "--methods", "nope"])


def test_budget_overrides():
    from unisafe_jax.cli import base_parser

    p = base_parser("t")
    P.add_budget_args(p)
    o = ["--out", "unused"]
    base = P.sizes_from_args(p.parse_args(["--preset", "quick"] + o))
    assert base == P.SIZES["quick"]
    s = P.sizes_from_args(p.parse_args(["--preset", "paper", "--wm-steps", "7", "--reach-updates", "9"] + o))
    assert (s.wm_steps, s.uq_steps, s.reach_updates) == (7, None, 9)
    assert s.num_expert == P.SIZES["paper"].num_expert
    with pytest.raises(ValueError, match="--wm-steps must be >= 1"):
        P.sizes_from_args(p.parse_args(["--preset", "quick", "--wm-steps", "0"] + o))


def test_quick_preset_budget():
    """The quick preset trains the ensemble 500 steps and the DDQN 4000 updates (1000 / 6000 before
    2026-12-24): on the 2-core CPU the three-seed main job gave the same picture at both budgets
    (LatentSafe FPR 0.266 / 0.272, UNISafe 0.204 / 0.200, same cached world models) and the old one
    took 10 min 17 s (13 min 39 s on a contended host, bit-identical results); the world model keeps 2000."""
    from unisafe_jax.world_model import train_preset

    q = P.SIZES["quick"]
    assert (q.uq_steps, q.reach_updates) == (500, 4000)
    assert train_preset("quick").steps == 2000
    assert P.SIZES["paper"].uq_steps is None and P.SIZES["paper"].reach_updates is None   # the paper's own


def test_data_overrides():
    """--num-expert / --num-random replace the preset's trajectory counts and nothing else (the dataset
    stage keys on the counts it is given: Pipeline.dataset's cfg)."""
    from unisafe_jax.cli import base_parser

    p = base_parser("t")
    P.add_budget_args(p)
    P.add_data_args(p)
    o = ["--out", "unused"]
    s = P.sizes_from_args(p.parse_args(["--preset", "smoke", "--num-expert", "5", "--num-random", "0"] + o))
    assert (s.num_expert, s.num_random) == (5, 0)
    assert dataclasses.replace(s, num_expert=P.SIZES["smoke"].num_expert,
                               num_random=P.SIZES["smoke"].num_random) == P.SIZES["smoke"]
    with pytest.raises(ValueError, match="--num-expert must be >= 1"):
        P.sizes_from_args(p.parse_args(["--preset", "quick", "--num-expert", "0"] + o))
    with pytest.raises(ValueError, match="--num-random must be >= 0"):
        P.sizes_from_args(p.parse_args(["--preset", "quick", "--num-random", "-1"] + o))
    q = base_parser("t")                                  # the OOD-only setting has no random-action data
    P.add_data_args(q, random=False)
    with pytest.raises(SystemExit):
        q.parse_args(["--preset", "quick", "--num-random", "3"] + o)


def test_obstacle_value_epsilon_imagined_on_a_copy_of_the_run(obstacle_run, tmp_path, capsys):
    """--value-epsilon imagined: the run's stages are reused, only UNISafe's value is retrained (tag
    _epsimg) with the threshold calibrated on imagined rollouts; the evaluation keeps the posterior
    eps_hat, and results.json / results.md say which threshold the value had."""
    import shutil

    from experiments import dubins_obstacle
    from unisafe_jax.reachability import api as R

    out, base = obstacle_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    capsys.readouterr()
    res = dubins_obstacle.experiment(P.SIZES["smoke"], run, seeds=[0], value_epsilon="imagined")
    log = capsys.readouterr().out
    assert "reach_unisafe_epsimg" in log and "running" in log
    for stage in ("world_model_", "uncertainty_", "reach_latentsafe_"):
        line = next(x for x in log.splitlines() if x.startswith(f"[{stage}"))
        assert "cached" in line, line                                   # reused, not retrained
    assert res["value_epsilon"] == "imagined" and np.isfinite(res["value_epsilon_per_seed"][0])
    assert res["epsilon_hat"] == base["epsilon_hat"]                    # the filter's threshold is unchanged
    assert res["value_epsilon_reports"][0]["windows"] > 0
    assert "`--value-epsilon imagined`" in (run / "results.md").read_text()
    # per_kind: the same imagined threshold for the imagined transitions, eps_hat for each rollout's first
    # (posterior) one -- another DDQN stage (tag _epskind) whose value records both thresholds
    capsys.readouterr()
    res_k = dubins_obstacle.experiment(P.SIZES["smoke"], run, seeds=[0], value_epsilon="per_kind")
    log = capsys.readouterr().out
    assert "reach_unisafe_epskind" in log and "value threshold on imagined ID rollouts" in log
    assert res_k["value_epsilon_per_seed"] == res["value_epsilon_per_seed"]   # calibrated once, the same way
    value = R.SafetyValue.load(next((run / "stages").glob("reach_unisafe_epskind_*")))
    assert value.metrics["start_epsilon"] == pytest.approx(base["epsilon_hat"][0])
    assert value.metrics["epsilon"] == pytest.approx(res["value_epsilon_per_seed"][0])
    assert "for each rollout's first (posterior) one" in (run / "results.md").read_text()
    with pytest.raises(ValueError, match="unknown value_epsilon 'x'"):
        dubins_obstacle.experiment(P.SIZES["smoke"], tmp_path / "bad", value_epsilon="x")
    assert not (tmp_path / "bad").exists()


def test_api_rejects_unknown_uq_method_before_any_work(tmp_path):
    from experiments import dubins_obstacle

    with pytest.raises(ValueError, match="unknown uq_method 'entropy'"):
        dubins_obstacle.experiment(P.SIZES["smoke"], tmp_path / "run", uq_method="entropy")
    assert not (tmp_path / "run").exists()


def test_exceedance_rates_checks_its_stage_overrides_before_any_work(tmp_path, capsys):
    """A run's stage overrides are the tool's (so it reuses the run's stages): one of the other task or out
    of range stops it with the option's name before anything is written."""
    from experiments import exceedance_rates

    for argv, msg in ((["--task", "blocks", "--num-expert", "5"], "--num-expert is not a blocks option"),
                      (["--task", "dubins", "--wm-set", "failure_lead=3"], "--wm-set is not a dubins option"),
                      (["--task", "dubins", "--num-expert", "0"], "--num-expert must be >= 1")):
        with pytest.raises(SystemExit):
            exceedance_rates.main(argv + ["--preset", "smoke", "--out", str(tmp_path / "x")])
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_exceedance_rates_never_wipes_the_runs_stages(obstacle_run, tmp_path, capsys):
    """Pointed at a run with a budget the run was not made with, the tool stops with the difference and
    the run's world model is untouched; --recompute-changed (on a copy of the run) retrains it."""
    import shutil

    from experiments import exceedance_rates

    out, _ = obstacle_run
    wm_dirs = [p for p in (out / "stages").iterdir() if p.name.startswith("world_model")]
    assert wm_dirs
    before = {p: (p / "stage.json").read_bytes() for p in wm_dirs}
    argv = ["--task", "dubins", "--setting", "obstacle", "--preset", "smoke", "--wm-steps", "7"]
    with pytest.raises(SystemExit):
        exceedance_rates.main(argv + ["--out", str(out)])
    err = capsys.readouterr().err
    assert "steps: 20 -> 7" in err and "--recompute-changed" in err and "left as it is" in err
    assert {p: (p / "stage.json").read_bytes() for p in wm_dirs} == before
    import re

    name = re.search(r"stages/(world_model\S*) holds", err).group(1)   # the stage in the way (other tests
    copy = tmp_path / "copy"                                            # may add world models to this run)
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns(".lock*"))
    exceedance_rates.main(argv + ["--recompute-changed", "--out", str(copy)])
    assert read_json(copy / "stages" / name / "stage.json")["config"]["train"]["steps"] == 7
    assert read_json(out / "stages" / name / "stage.json")["config"]["train"]["steps"] == 20


def test_exceedance_rates_cli_on_the_obstacle_run(obstacle_run, capsys):
    """The issue-30 tool on a run directory: reuses its stages and writes shares that obey what any
    exceedance table must: per-step shares and the overall share in [0, 1], the overall share between
    the per-step extremes (it is their weighted mean), and the share of windows crossing at least once
    no smaller than any single step's share."""
    from experiments import exceedance_rates

    out, _ = obstacle_run
    capsys.readouterr()
    res = exceedance_rates.main(["--task", "dubins", "--setting", "obstacle", "--preset", "smoke", "--out", str(out)])
    log = capsys.readouterr().out
    assert "cached" in log and "running" not in log, log          # the run's stages, none retrained
    s = res["seeds"][0]
    for kind in ("imagined_sample", "imagined_mean"):
        per = [v for v in s[kind]["per_step"] if v is not None]
        assert per and all(0.0 <= v <= 1.0 for v in per), kind
        assert min(per) - 1e-9 <= s[kind]["overall"] <= max(per) + 1e-9, kind
        assert s[kind]["crossed_once"] >= max(per) - 1e-9, kind
    assert 0.0 <= s["posterior_all"]["overall"] <= 1.0
    assert (out / "exceedance_rates.md").read_text().startswith("# Exceedance rates (dubins, obstacle")
    assert (out / "exceedance_rates.png").stat().st_size > 1000


def test_world_model_curve_on_the_obstacle_runs_data(obstacle_run, tmp_path):
    """experiments.world_model_curve on the obstacle run's dataset: a row per milestone with the probes'
    figures in range and the files; a rerun keeps the measured rows (read back from curve.json) without
    training (resuming with more milestones: tests/world_model/test_training.py)."""
    from experiments import world_model_curve as C

    out, _ = obstacle_run
    data = next((out / "stages").glob("dataset_obstacle_*"))
    argv = ["--preset", "smoke", "--data", str(data), "--milestones", "5", "--out", str(tmp_path / "c"), "--no-progress",
            "--perception-steps", "8"]
    res = C.main(argv)
    stamp = (tmp_path / "c" / "perception.json").stat().st_mtime_ns
    again = C.main(argv)
    assert (tmp_path / "c" / "perception.json").stat().st_mtime_ns == stamp      # the rerun keeps the ceiling
    ceiling = read_json(tmp_path / "c" / "perception.json")
    assert [r["step"] for r in ceiling["summary"]] == [2, 4, 8] and ceiling["train_frames"] > 0
    assert all(r["heading_r2"] <= 1.0 and r["position_r2"] <= 1.0 for r in ceiling["summary"])
    assert "| 8 |" in (tmp_path / "c" / "perception.md").read_text()
    other = C.main(argv[:-1] + ["4"])                          # another ceiling budget: remeasured, not refused
    assert [r["step"] for r in read_json(tmp_path / "c" / "perception.json")["summary"]] == [1, 2, 4]
    assert [r["heading_r2"] for r in other["rows"]] == [r["heading_r2"] for r in res["rows"]]
    assert [r["step"] for r in res["rows"]] == [5] == [r["step"] for r in again["rows"]]
    kept = ("train_seconds", "sign_acc_10", "position_r2", "heading_r2", "kl")
    assert [again["rows"][0][k] for k in kept] == [res["rows"][0][k] for k in kept]
    r = res["rows"][0]
    for k in ("sign_acc_5", "sign_acc_10", "vanished_20"):
        assert r[k] is None or 0.0 <= r[k] <= 1.0, (k, r[k])
    assert r["heading_r2"] is None or r["heading_r2"] <= 1.0
    assert res["meta"]["image_size"] == 64 and res["meta"]["device"]["backend"] == "cpu"
    for f in ("curve.json", "results.md", "curve.png", "open_loop_5.png"):
        assert (tmp_path / "c" / f).stat().st_size > 100, f
    assert "| 5 |" in (tmp_path / "c" / "results.md").read_text()
    for bad in ("10,5", "0", "a"):
        with pytest.raises(SystemExit):
            C.main(["--preset", "smoke", "--data", str(data), "--milestones", bad, "--out", str(tmp_path / "bad")])
    with pytest.raises(SystemExit):      # not a dataset directory: refused before --out is claimed
        C.main(["--preset", "smoke", "--data", str(tmp_path), "--out", str(tmp_path / "bad2")])
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad2").exists()


def test_world_model_curve_state_observation_control(obstacle_run, tmp_path):
    """--observation pose / xy: the same curve on the state vector of the same trajectories (no strips),
    here on the expert trajectories only (--train-policy); the options are refused where they do not
    apply, before --out is claimed."""
    from experiments import world_model_curve as C

    out, _ = obstacle_run
    data = next((out / "stages").glob("dataset_obstacle_*"))
    base = ["--preset", "smoke", "--data", str(data), "--milestones", "5", "--no-progress"]
    res = C.main(base + ["--observation", "pose", "--heading-noise", "10", "--train-policy", "expert",
                         "--out", str(tmp_path / "p")])
    r, meta = res["rows"][0], res["meta"]
    assert meta["observation"] == "pose" and meta["heading_noise_deg"] == 10.0 and meta["image_size"] is None
    assert meta["train_policy"] == "expert" and meta["train_trajectories"] == P.SIZES["smoke"].num_expert
    assert r["summary"]["car_error"] is not None and r["vanished_20"] == 0.0   # a vector model always "draws" the car
    assert r["heading_r2"] is None or r["heading_r2"] <= 1.0
    md = (tmp_path / "p" / "results.md").read_text()
    assert "(expert only), observed as state (x, y, cos θ, sin θ), heading noise 10°" in md
    assert not list((tmp_path / "p").glob("open_loop_*.png")) and (tmp_path / "p" / "curve.png").exists()
    for i, bad in enumerate((["--heading-noise", "5"], ["--observation", "xy", "--heading-noise", "5"],
                             ["--observation", "pose", "--position-noise", "-1"],
                             ["--observation", "pose", "--heading-noise", "nan"],
                             ["--observation", "xy", "--image-size", "32"], ["--num-random", "3"],
                             ["--observation", "pose", "--perception-steps", "4"], ["--perception-steps", "-1"])):
        with pytest.raises(SystemExit):
            C.main(base + bad + ["--out", str(tmp_path / f"bad{i}")])
        assert not (tmp_path / f"bad{i}").exists()
