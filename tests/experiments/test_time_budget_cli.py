"""--time-budget on a Dubins experiment's CLI, from kept rates (no probe: a fake rate table in
DIR/time_budget.json): --dry-run prints the plan and stops; a budget too small for the fixed work is
refused naming it, before any training."""

import json

import pytest

from experiments import _dubins_pipeline as P
from experiments import _dubins_loop as L
from experiments import dubins_obstacle

# 20 min of fixed work (data, evaluation) + 3200 s of training at the preset's lengths
_row = lambda steps, step_s, q: {"steps": steps, "step_s": step_s, "compile_s": 0.0, "fixed_s": 0.0,
                                 "seconds": steps * step_s, "quantum": q, "note": "fake"}
FAKE_ROWS = {"world_model": _row(20, 100.0, 10), "uncertainty": _row(20, 10.0, 5), "reachability": _row(100, 10.0, 50),
             "data": {"trains": False, "fixed_s": 600.0, "seconds": 600.0, "note": "fake"},
             "evaluation": {"trains": False, "fixed_s": 600.0, "seconds": 600.0, "note": "fake"}, "total": {"seconds": 4400.0}}


def _seed_rates(out):
    key = L.budget_key("dubins_obstacle", P.SIZES["smoke"], [0], 2, 1, {})
    out.mkdir(parents=True, exist_ok=True)
    from unisafe_jax.io import to_jsonable
    (out / "time_budget.json").write_text(json.dumps({"key": to_jsonable(key), "plans": {}, "measured": "test",
                                                      "estimate": {"rows": FAKE_ROWS, "device": "fake",
                                                                   "probe_seconds": 0.0}}))


def test_dry_run_with_a_budget_prints_the_plan(tmp_path, capsys):
    _seed_rates(tmp_path)
    # 55 min x 0.85 = 2805 s usable - 1200 s fixed - 200 s of whole ensemble = 1405 s (less the ground
    # truth's seconds) for 3000 s of world model + DDQN
    with pytest.raises(SystemExit) as e:
        dubins_obstacle.main(["--preset", "smoke", "--out", str(tmp_path), "--time-budget", "55", "--dry-run"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "Time budget 55.0 min" in text
    saved = json.loads((tmp_path / "time_budget.json").read_text())
    plan = saved["plans"]["55 min, margin 0.15"]
    assert 0.45 < plan["fraction"] <= 1405 / 3000 and plan["steps"]["world_model"] in (9, 10)
    assert plan["steps"]["reachability"] < 50 or plan["steps"]["reachability"] == 50
    # the ensemble (200 s of the 3200) trains whole; the common fraction cuts the others
    assert plan["kept_full"] == ["uncertainty"] and plan["steps"]["uncertainty"] == 20
    assert plan["planned_s"] <= plan["usable_s"]
    assert not any((tmp_path / "stages").glob("world_model*"))                        # nothing trained


def test_budget_too_small_is_refused_naming_the_fixed_work(tmp_path, capsys):
    _seed_rates(tmp_path)
    with pytest.raises(SystemExit) as e:
        dubins_obstacle.main(["--preset", "smoke", "--out", str(tmp_path), "--time-budget", "0.5"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "data 10.0 min" in err and "evaluation 10.0 min" in err
    assert not any((tmp_path / "stages").glob("dataset*"))


def test_time_budget_must_be_positive():
    from unisafe_jax.cli import base_parser

    p = base_parser("t")
    P.add_budget_args(p)
    for bad in ("0", "-3", "nan"):
        with pytest.raises(ValueError, match="--time-budget must be a positive"):
            P.sizes_from_args(p.parse_args(["--preset", "smoke", "--out", "unused", "--time-budget", bad]))
    assert P.sizes_from_args(p.parse_args(["--preset", "smoke", "--out", "u", "--time-budget", "5"])) == P.SIZES["smoke"]
