"""The --time-budget planner (experiments._plan) on fake rate tables: a budget that exactly fits a
known plan, the common scale of the training lengths, the cap at the preset, whole chunks, and the
errors naming what does not fit; the plan kept under --out and reused."""

import pytest

from experiments._plan import (BudgetError, StageRate, budget_plan, departure_line, plan_budget, plan_table,
                               rows_to_stages, scaled_sizes)

# world model 1000 steps x 10 ms + 5 s compile, ensemble 500 x 2 ms + 2 s, DDQN 2000 x 5 ms + 3 s,
# data 10 s and evaluation 20 s of fixed work: 21 s of training + 40 s fixed = 61 s at full length
STAGES = [StageRate("world_model", 1000, 0.010, 5.0, quantum=100),
          StageRate("uncertainty", 500, 0.002, 2.0, quantum=20),
          StageRate("reachability", 2000, 0.005, 3.0, quantum=20),
          StageRate("data", fixed_s=10.0), StageRate("evaluation", fixed_s=20.0)]


def _probe_rows(stages):
    """A probe's rows that give back ``stages`` (rows_to_stages' inverse)."""
    return {s.name: ({"steps": s.steps, "fixed_s": s.fixed_s, "seconds": s.fixed_s + s.steps * s.step_s,
                      "quantum": s.quantum} if s.steps else {"trains": False, "fixed_s": s.fixed_s, "seconds": s.fixed_s})
            for s in stages}


def test_budget_exactly_fitting_the_preset_gives_the_preset():
    plan = plan_budget(STAGES, 61.0, margin=0.0)
    assert plan["fraction"] == pytest.approx(1.0)
    assert plan["steps"] == {"world_model": 1000, "uncertainty": 500, "reachability": 2000}
    assert plan["planned_s"] == pytest.approx(61.0)
    # with a margin the same run needs budget / (1 - margin)
    plan = plan_budget(STAGES, 61.0 / 0.8, margin=0.2)
    assert plan["steps"]["world_model"] == 1000 and plan["planned_s"] <= plan["usable_s"] + 1e-9


def test_larger_budget_never_trains_longer_than_the_preset():
    plan = plan_budget(STAGES, 3600.0, margin=0.1)
    assert plan["fraction"] == 1.0 and plan["steps"] == plan["preset_steps"]


def test_half_the_training_time_halves_every_stage_in_whole_chunks():
    # 40 s fixed + 10.5 s = half of the 21 s of training
    plan = plan_budget(STAGES, 50.5, margin=0.0)
    assert plan["fraction"] == pytest.approx(0.5)
    # one common fraction (the paper's ratios between stages), rounded down to whole chunks
    assert plan["steps"] == {"world_model": 500, "uncertainty": 240, "reachability": 1000}
    by_hand = 40.0 + 500 * 0.010 + 240 * 0.002 + 1000 * 0.005
    assert plan["planned_s"] == pytest.approx(by_hand) and by_hand <= 50.5
    assert plan["seconds"]["world_model"] == pytest.approx(5.0 + 5.0)


def test_time_already_spent_counts_against_the_budget():
    plan = plan_budget(STAGES, 50.5 + 5.25, margin=0.0, elapsed_s=5.25)
    assert plan["fraction"] == pytest.approx(0.5) and plan["usable_s"] == pytest.approx(50.5)


def test_a_length_below_one_chunk_is_kept_as_one_short_chunk():
    plan = plan_budget(STAGES, 40.0 + 0.021 * 50, margin=0.0)      # fraction 0.05
    assert plan["steps"]["world_model"] == 50 and plan["steps"]["uncertainty"] == 20   # 25 -> one chunk of 20


def test_budget_too_small_for_data_and_evaluation_names_them():
    with pytest.raises(BudgetError) as err:
        plan_budget(STAGES, 35.0, margin=0.0)
    msg = str(err.value)
    assert "evaluation 0.3 min" in msg and "data 0.2 min" in msg and "at least 0.7 min" in msg


def test_budget_leaving_a_stage_no_step_names_the_stage():
    with pytest.raises(BudgetError, match="'world_model' would get 0 of its 1000 steps"):
        plan_budget(STAGES, 40.001, margin=0.0)
    with pytest.raises(BudgetError, match="positive"):
        plan_budget(STAGES, 0.0)


def test_rows_of_a_probe_become_stages():
    rows = {"world_model": {"steps": 1000, "compile_s": 5.0, "fixed_s": 5.0, "seconds": 15.0, "quantum": 100},
            "data": {"steps": 7, "trains": False, "fixed_s": 10.0, "seconds": 10.0},
            "evaluation": {"trains": False, "fixed_s": 20.0, "seconds": 20.0}, "total": {"seconds": 45.0}}
    st = {s.name: s for s in rows_to_stages(rows)}
    assert set(st) == {"world_model", "data", "evaluation"}
    assert st["world_model"].step_s == pytest.approx(0.01) and st["world_model"].quantum == 100
    assert st["data"].steps == 0 and st["data"].fixed_s == 10.0


def test_plan_is_kept_and_reused_and_scales_the_sizes(tmp_path):
    from experiments._dubins_pipeline import SIZES

    rows = _probe_rows(STAGES)
    calls = []

    def probe():
        calls.append(1)
        return {"rows": rows, "device": "fake", "probe_seconds": 0.0}

    key = {"experiment": "x", "seeds": [0, 1]}
    rec = budget_plan(tmp_path, key, 50.5 / 60, probe, margin=0.0, log=lambda m: None)
    again = budget_plan(tmp_path, key, 50.5 / 60, probe, margin=0.0, log=lambda m: None, started=0.0)
    assert len(calls) == 1 and again["plan"] == rec["plan"]            # a resumed run gets the same lengths
    full = budget_plan(tmp_path, key, 61.0 / 60, probe, margin=0.0, log=lambda m: None)
    assert len(calls) == 1 and full["plan"]["fraction"] == pytest.approx(1.0)   # new budget, kept rates
    budget_plan(tmp_path, {**key, "seeds": [0]}, 50.5 / 60, probe, margin=0.0, log=lambda m: None)
    assert len(calls) == 2                                             # another configuration: measured again
    sizes = scaled_sizes(SIZES["smoke"], rec["plan"])
    assert (sizes.wm_steps, sizes.uq_steps, sizes.reach_updates) == (500, 240, 1000)
    assert sizes.num_expert == SIZES["smoke"].num_expert
    assert "500 of 1000" in departure_line(rec["plan"]) and "x 0.500" in plan_table(rec["plan"])


def test_keep_full_trains_the_named_stage_whole_and_scales_the_rest_by_hand():
    # the ensemble at its 500 steps is fixed work (2 s + 1 s): 41 s fixed, 9.5 s left for the 20 s of
    # world model + DDQN training -> fraction 0.475: world model 475 -> 400 (chunks of 100), DDQN 950 -> 940
    plan = plan_budget(STAGES, 50.5, margin=0.0, keep_full=("uncertainty",))
    assert plan["fraction"] == pytest.approx(9.5 / 20.0)
    assert plan["steps"] == {"world_model": 400, "uncertainty": 500, "reachability": 940}
    assert list(plan["steps"]) == ["world_model", "uncertainty", "reachability"]
    assert plan["preset_steps"] == {"world_model": 1000, "uncertainty": 500, "reachability": 2000}
    assert plan["kept_full"] == ["uncertainty"]
    assert plan["seconds"]["uncertainty"] == pytest.approx(3.0)
    assert plan["planned_s"] == pytest.approx(41.0 + 400 * 0.010 + 940 * 0.005)
    assert "ensemble kept at its preset length" in departure_line(plan, {"uncertainty": "ensemble"})
    assert "uncertainty kept whole" in plan_table(plan)
    # a bare stage name is that stage, not its characters
    assert plan_budget(STAGES, 50.5, margin=0.0, keep_full="uncertainty")["steps"] == plan["steps"]
    # without keep_full the same budget halves the ensemble too (the common fraction)
    assert plan_budget(STAGES, 50.5, margin=0.0)["steps"]["uncertainty"] == 240


def test_keep_full_falls_back_to_the_common_fraction_when_the_whole_stage_does_not_fit():
    # 40.9 s: the whole ensemble (3 s) beside 38 s of other fixed work does not fit; everything is scaled
    # by 0.9 / 21: world model 42 (below one chunk, kept), ensemble 21 -> 20, DDQN 85 -> 80
    plan = plan_budget(STAGES, 40.9, margin=0.0, keep_full=("uncertainty",))
    assert plan["kept_full"] == [] and plan["fraction"] == pytest.approx(0.9 / 21.0)
    assert plan["steps"] == {"world_model": 42, "uncertainty": 20, "reachability": 80}
    # a budget that holds every stage whole: nothing is "kept", the preset is the plan
    whole = plan_budget(STAGES, 61.0, margin=0.0, keep_full=("uncertainty",))
    assert whole["kept_full"] == [] and whole["steps"] == whole["preset_steps"]
    with pytest.raises(ValueError, match="keep_full names no stage"):
        plan_budget(STAGES, 50.5, keep_full=("ensemble",))
    with pytest.raises(ValueError, match="keep_full_share"):
        plan_budget(STAGES, 50.5, keep_full=("uncertainty",), keep_full_share=1.5)


def test_keep_full_gives_way_when_it_would_cost_the_other_stages_more_than_its_share():
    # 43 s: 3 s of training time; the whole ensemble's 1 s is a third of it (> the default quarter), so the common
    # fraction 3 / 21 scales everything: world model 142 -> 100, ensemble 71 -> 60, DDQN 285 -> 280
    plan = plan_budget(STAGES, 43.0, margin=0.0, keep_full=("uncertainty",))
    assert plan["kept_full"] == [] and plan["fraction"] == pytest.approx(3.0 / 21.0)
    assert plan["steps"] == {"world_model": 100, "uncertainty": 60, "reachability": 280}
    # a larger share allows it: 2 s left for 20 s of world model + DDQN -> fraction 0.1
    wide = plan_budget(STAGES, 43.0, margin=0.0, keep_full=("uncertainty",), keep_full_share=0.5)
    assert wide["kept_full"] == ["uncertainty"] and wide["fraction"] == pytest.approx(0.1)
    assert wide["steps"] == {"world_model": 100, "uncertainty": 500, "reachability": 200}


def test_a_plan_saved_before_keep_full_still_prints():
    old = plan_budget(STAGES, 50.5, margin=0.0)
    del old["kept_full"]
    assert "kept" not in departure_line(old) and "kept" not in plan_table(old)
    two = {**plan_budget(STAGES, 50.5, margin=0.0), "kept_full": ["uncertainty", "reachability"]}
    assert "kept at their preset length" in departure_line(two)


def test_the_dubins_experiments_keep_the_ensemble_whole(tmp_path):
    from experiments._dubins_loop import KEEP_WHOLE
    from experiments._dubins_pipeline import SIZES

    rows = _probe_rows(STAGES)
    rec = budget_plan(tmp_path, {"experiment": "x"}, 50.5 / 60, lambda: {"rows": rows, "device": "fake"},
                      margin=0.0, log=lambda m: None, keep_full=KEEP_WHOLE)
    sizes = scaled_sizes(SIZES["smoke"], rec["plan"])
    assert (sizes.wm_steps, sizes.uq_steps, sizes.reach_updates) == (400, 500, 940)
