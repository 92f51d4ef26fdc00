"""The block-plucking experiment end to end at the ``smoke`` preset (MJX on the CPU, a few minutes).

Numbers are not asserted at smoke scale (eight 80-step trajectories, 20 world-model steps); what
is checked: the stages run as library calls, the files and keys exist, every rate is in [0, 1],
the calibration check of each filter is present. (Stage caching is tested by the Dubins
experiments, the closed loop's bookkeeping on a toy env in tests/evaluation.)
"""

import json

import numpy as np
import pytest

from experiments import _blocks_pipeline as P
from experiments import _blocks_loop as L
from experiments import _blocks_tables as T


@pytest.fixture(scope="module")
def plucking_run(tmp_path_factory):
    from experiments import blocks_plucking

    out = tmp_path_factory.mktemp("blocks")
    return out, blocks_plucking.experiment("smoke", out)


def test_plucking_smoke_files_keys_rates(plucking_run):
    out, _ = plucking_run
    for f in ("results.json", "results.md", "rates.png", "filter.png"):
        assert (out / f).exists() and (out / f).stat().st_size > 100, f
    on_disk = json.loads((out / "results.json").read_text())
    # the paper's Table 2 protocol for every row, and each method that can HALT once more with a latched HALT
    latched = {m + L.LATCHED for m in P.SIZES["smoke"].methods if m.startswith("unisafe_")}
    assert set(on_disk["methods"]) == set(P.SIZES["smoke"].methods) | latched
    assert all(("latched" in r["halt_protocol"]) == m.endswith(L.LATCHED) for m, r in on_disk["methods"].items())
    assert "HALT latched" in (out / "results.md").read_text()
    for m, r in on_disk["methods"].items():
        for k in ("success", "failure", "incompletion", "filtered_mean", "filtered_std", "halt_rate",
                  "seq_length_mean", "model_error"):
            assert k in r, (m, k)
        assert r["success"] + r["failure"] + r["incompletion"] == pytest.approx(1.0)
        assert r["episodes"] == P.SIZES["smoke"].eval_envs
        assert np.isfinite(r["model_error"]["mean"])
        if m != "no_filter":
            c = r["calibration_check"]
            assert c["steps"] > 0 and 0.0 <= c["u_above_eps_data"] <= 1.0
    assert T.check_rates(on_disk["methods"]) == []
    assert on_disk["methods"]["no_filter"]["filtered_mean"] == 0.0
    md = (out / "results.md").read_text()
    assert "No filter" in md and "UNISafe" in md and "paper" in md


def test_block_value_acts_on_six_dims_with_the_authors_bound(plucking_run):
    """Issue 30: SAC explores and stores 6-D end-effector actions bounded by 0.5 (the gripper is the task
    policy's); the horizon ends imagined episodes; eps_hat calibrates on the whole calibration split and
    the filter checks read a separate id_eval split."""
    from unisafe_jax.reachability.api import SafetyValue

    out, _ = plucking_run
    dirs = sorted(out.glob("stages/reach_unisafe*"))
    assert dirs, list(out.glob("stages/*"))
    v = SafetyValue.load(dirs[0])
    assert v.action_dim == P.FALLBACK_DIMS == 6 and v.solver_config.max_action == P.MAX_ACTION == 0.5
    assert v.metrics["time_limit"] == "terminal" and v.ood_form == "wide"
    assert v.solver_config.gamma_schedule == "step"
    data = next(out.glob("stages/dataset_*"))
    assert (data / "id_eval").is_dir() and (data / "calibration").is_dir()


def test_methods_argument_is_checked():
    with pytest.raises(ValueError, match="unknown method"):
        P.parse_methods("unisafe,nonsense")
    assert P.parse_methods("all") == P.METHODS


def test_filter_rows_are_checked_and_named():
    import argparse

    from experiments import blocks_plucking

    assert blocks_plucking._filter_rows("hold,stay") == ("hold", "stay")
    with pytest.raises(argparse.ArgumentTypeError, match="brake"):
        blocks_plucking._filter_rows("hold,brake")
    with pytest.raises(ValueError, match="unknown filter rows"):
        L.closed_loop_all({}, None, None, P.SIZES["smoke"], None, filter_rows=("brake",))
    assert L.base_method("unisafe_jrd_abs_hold") == "unisafe_jrd_abs" == L.base_method("unisafe_jrd_abs_latched")
    assert L.base_method("latentsafe_stay") == "latentsafe" == L.base_method("latentsafe")
    assert "held" in P.LABELS["latentsafe_hold"] and "stays" in P.LABELS["unisafe_jrd_abs_stay"]


@pytest.fixture(scope="module")
def lompo_run(plucking_run):
    from experiments import blocks_lompo

    out, _ = plucking_run            # same --out: the dataset, world model, ensemble and value are reused
    return out, blocks_lompo.experiment("smoke", out)


def test_lompo_smoke_reuses_the_plucking_stages_and_writes_its_table(lompo_run):
    out, res = lompo_run
    for f in ("lompo.json", "lompo.md", "lompo_rates.png", "lompo_filter.png"):
        assert (out / f).exists() and (out / f).stat().st_size > 100, f
    on_disk = json.loads((out / "lompo.json").read_text())
    assert set(on_disk["methods"]) == {"lompo_no_filter", "lompo_unisafe"}
    for m, r in on_disk["methods"].items():
        assert r["success"] + r["failure"] + r["incompletion"] == pytest.approx(1.0)
        assert r["episodes"] == P.SIZES["smoke"].eval_envs and np.isfinite(r["model_error"]["mean"])
    assert on_disk["methods"]["lompo_no_filter"]["filtered_mean"] == 0.0
    assert T.check_rates(on_disk["methods"]) == []
    cached = {k for k, v in on_disk["stages"].items() if v["cached"]}
    assert any(k.startswith("dataset_") for k in cached) and any(k.startswith("world_model_") for k in cached)
    assert any(k.startswith("reach_unisafe") for k in cached), cached
    assert np.isfinite(on_disk["reward_head"]["train_r2"])
    tp = on_disk["task_policies"]["lompo"]
    assert set(tp["imagined_policy"]) == {"reward", "penalty", "penalized_reward"}
    chk = on_disk["action_check"]["lompo"]
    assert chk["rows"] > 0 and all(0.0 <= chk[k]["above_eps"] <= 1.0 for k in ("data", "policy", "random"))
    md = (out / "lompo.md").read_text()
    assert "LOMPO, no filter" in md and "UNISafe" in md and "paper" in md


def test_paper_rows_are_keyed_by_our_method_names():
    """A paper figure under a key no method has would silently drop out of results.md."""
    from experiments import blocks_lompo, blocks_plucking

    assert set(blocks_plucking.PAPER_NORMAL) <= set(P.METHODS)
    assert set(blocks_plucking.PAPER_HARD_DREAMER) <= set(P.METHODS)
    for rows in blocks_lompo.PAPER.values():
        assert set(rows) <= set(blocks_lompo.LABELS)


def test_calibration_window_option_reaches_the_threshold(plucking_run):
    """``--calibration-window W`` reaches the uncertainty stage: its conformal report records W and,
    the window maximum being >= every step's score, eps_hat is at least the per-transition one."""
    import argparse
    import dataclasses

    p = argparse.ArgumentParser()
    P.add_args(p)
    p.add_argument("--preset", default="smoke")
    sizes = P.sizes_from_args(p.parse_args(["--calibration-window", "30"]))
    assert sizes.calibration_window == 30 and P.sizes_from_args(p.parse_args([])).calibration_window == 1
    with pytest.raises(ValueError, match="calibration-window must be >= 1"):
        P.sizes_from_args(p.parse_args(["--calibration-window", "0"]))
    with pytest.raises(ValueError, match="--num-id-eval must be >= 0, got -1"):      # 0 is allowed: hold out of calibration
        P.sizes_from_args(p.parse_args(["--num-id-eval", "-1"]))
    assert P.sizes_from_args(p.parse_args(["--num-id-eval", "0"])).num_id_eval == 0
    out, _ = plucking_run
    eps = {}
    for w in (1, 30):
        pipe = P.Pipeline(out, dataclasses.replace(P.SIZES["smoke"], calibration_window=w), setting="normal",
                          policy="scripted")
        data = pipe.dataset(0)
        u = pipe.obj(pipe.uncertainty(pipe.world_model(data, 0), data, "jrd_abs", 0))
        assert u.report["calibration"]["window"] == w
        eps[w] = u.epsilon_hat
    assert eps[30] >= eps[1]


def test_wm_set_option_reaches_the_world_model(plucking_run):
    """``--wm-set FIELD=VALUE`` is parsed into the sizes (bad fields and values refused naming the flag)
    and builds the world model with the field replaced, as its own stage beside the preset's."""
    import argparse
    import dataclasses

    p = argparse.ArgumentParser()
    P.add_args(p)
    p.add_argument("--preset", default="smoke")
    sizes = P.sizes_from_args(p.parse_args(["--wm-set", "failure_weighting=none", "--wm-set", "kl_free=0.5"]))
    assert sizes.wm_overrides == (("failure_weighting", "none"), ("kl_free", 0.5))
    assert P.sizes_from_args(p.parse_args([])).wm_overrides == ()
    for bad, word in (("no_such_field=1", "no_such_field"), ("kl_free=abc", "not a float"), ("failure_weighting", "FIELD=VALUE")):
        with pytest.raises(ValueError, match="--wm-set") as e:
            P.sizes_from_args(p.parse_args(["--wm-set", bad]))
        assert word in str(e.value)
    out, _ = plucking_run
    configs = {}
    for over in ((), (("failure_weighting", "none"),)):
        pipe = P.Pipeline(out, dataclasses.replace(P.SIZES["smoke"], wm_overrides=over), setting="normal",
                          policy="scripted")
        data = pipe.dataset(0)
        wm = pipe.world_model(data, 0)
        configs[over] = (pipe.obj(wm).config, wm["dir"])
    (base, base_dir), (none, none_dir) = configs[()], configs[(("failure_weighting", "none"),)]
    assert base.failure_weighting == "balanced" and none.failure_weighting == "none"
    assert dataclasses.replace(base, failure_weighting="none") == none and base_dir != none_dir


def test_reach_stage_key_follows_the_solver_defaults(plucking_run, monkeypatch):
    """The SAC stage's cache key holds the resolved solver config, so changing a SAC default (here the
    critic target's action) retrains the value instead of reusing a stale one."""
    import dataclasses

    from unisafe_jax.reachability import sac

    out, _ = plucking_run
    pipe = P.Pipeline(out, P.SIZES["smoke"], setting="normal", policy="scripted")
    data = pipe.dataset(0)
    wm = pipe.world_model(data, 0)
    uq = pipe.uncertainty(wm, data, "jrd_abs", 0)
    before = pipe.reachability(wm, data, "unisafe", 0, uq=uq)
    assert before["cached"]
    monkeypatch.setitem(sac.PRESETS, "smoke", dataclasses.replace(sac.PRESETS["smoke"], target_action="sample"))
    after = pipe.reachability(wm, data, "unisafe", 0, uq=uq)
    assert not after["cached"] and after["hash"] != before["hash"]
    assert after["config"]["solver"]["target_action"] == "sample"


def test_foresight_reuses_the_plucking_stages_and_writes_its_curve(plucking_run, capsys):
    """--no-value: the critics' read-outs and intervention_lead are tested in tests/evaluation (the smoke
    preset trains no LatentSafe value, and SAC here would add a minute)."""
    from experiments import block_foresight

    out, _ = plucking_run
    res = block_foresight.main(["--preset", "smoke", "--out", str(out), "--steps", "1,3,5,70", "--no-value"])
    log = capsys.readouterr().out
    for stage in ("dataset_normal_scripted_s0", "world_model_train_dataset_normal_scripted_s0"):
        assert f"[{stage}] cached" in log, log                                      # reused, not retrained
    for f in ("foresight.json", "foresight.md", "foresight.png"):
        assert (out / f).stat().st_size > 100, f
    assert res["rows"] and {r["t"] for r in res["rows"]} <= {1, 3, 5, 70} and res["intervention"] == {}
    for r in res["rows"]:
        assert set(r["auroc"]) == set(block_foresight.PROBES) | {"failure head now",
                                                                  "imagined min l_z (30 steps, data actions)"}
        assert all(np.isnan(v) or 0.0 <= v <= 1.0 for v in r["auroc"].values())
        assert 0 < r["scored"] <= res["scored_trajectories"] and 0.0 < r["doomed_share"] < 1.0
    assert "When is a failing pull foreseeable" in (out / "foresight.md").read_text()


def test_quick_value_trains_ten_thousand_updates_to_the_authors_gamma(tmp_path):
    """The quick block critic gets 10 000 SAC updates (at 3000 the seed-1 critic allowed 31 % of the
    future-safe held-out ID steps and UNISafe was filtered in 100 % of steps; RESULTS.md, issue 30), and
    its gamma schedule still ends where the authors' StepLRMargin(0.85, 4e3, 0.9999, 0.95) ends after
    their 200k updates: 1 - 0.15 * 0.95^50 (closed form, not the code's schedule)."""
    from unisafe_jax.reachability import api as R
    from unisafe_jax.reachability import sac

    pipe = P.Pipeline(tmp_path, P.SIZES["quick"], setting="normal", policy="scripted")
    for variant in ("latentsafe", "unisafe"):
        solver, sc = R.resolve_solver(pipe.reach_config(variant), False, P.FALLBACK_DIMS)
        assert solver == "sac" and sc.num_updates == 10_000
        assert sc.max_action == P.MAX_ACTION
        authors_end = 1.0 - 0.15 * 0.95 ** 50                       # 0.98846 after 50 periods of 4000
        assert float(sac.gamma_schedule(sc, sc.num_updates)) == pytest.approx(authors_end, abs=1e-5)
        assert float(sac.gamma_schedule(sc, 0)) == pytest.approx(0.85, abs=1e-6)
