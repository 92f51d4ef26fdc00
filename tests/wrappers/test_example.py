"""examples/filter_your_policy.py runs at smoke size on a saved filter and writes its outputs."""

import importlib.util
import json
from pathlib import Path

import pytest

from unisafe_jax.filter import save_filter

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "filter_your_policy.py"


def _load():
    spec = importlib.util.spec_from_file_location("filter_your_policy", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_runs_on_a_saved_filter(dubins_parts, tmp_path):
    save_filter(tmp_path / "filter", *dubins_parts, task={"env": "dubins", "failure": "obstacle"})
    summary = _load().main(["--preset", "smoke", "--filter", str(tmp_path / "filter"), "--out", str(tmp_path / "ex")])
    assert summary["failure"] == "obstacle"                        # --failure defaults to the filter's task
    on_disk = json.loads((tmp_path / "ex" / "summary.json").read_text())
    assert on_disk == summary
    for k in ("failure_rate_unfiltered", "failure_rate_filtered", "halt_rate", "fallback_step_share"):
        assert 0.0 <= summary[k] <= 1.0, k
    assert (tmp_path / "ex" / "trajectories.png").stat().st_size > 5000


def test_unsafe_policy_heads_for_the_disc():
    """Without a filter the example's policy reaches the disc from most starts (it is the point)."""
    import jax

    from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig

    mod = _load()
    pose, fail, alive, _, _, start = mod.rollout(DubinsEnv(DubinsEnvConfig(image_size=8, start_heading="goal")),
                                          jax.random.PRNGKey(0), 32, 40)
    assert fail.any(0).mean() > 0.8
    assert start.shape == (32, 3)


def test_example_refuses_a_missing_filter(tmp_path):
    with pytest.raises(Exception, match="filter"):
        _load().main(["--preset", "smoke", "--filter", str(tmp_path / "nothing"), "--out", str(tmp_path / "ex")])


def test_wrap_anywhere_runs_brax_training_and_a_gym_vector_env(dubins_parts, tmp_path):
    pytest.importorskip("gymnasium")
    spec = importlib.util.spec_from_file_location("wrap_anywhere", EXAMPLE.parent / "wrap_anywhere.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    save_filter(tmp_path / "filter", *dubins_parts, task={"env": "dubins", "failure": "obstacle"})
    summary = mod.main(["--preset", "smoke", "--filter", str(tmp_path / "filter"), "--out", str(tmp_path / "w")])
    brax, vec = summary["brax_training_wrap"], summary["gymnasium_sync_vector_env"]
    assert brax["episode_metrics_keys"] == ["filter_allowed", "filter_halted", "filter_intervened", "filter_invalid"]
    for s in (brax, vec):
        assert 0.0 <= s["filter_intervened_rate"] + s["filter_halted_rate"] <= 1.0
        assert s["cost_rate"] == pytest.approx(s["filter_intervened_rate"] + s["filter_halted_rate"])
    assert json.loads((tmp_path / "w" / "summary.json").read_text()) == summary


def test_the_shipped_tiny_filter_loads_and_wraps_the_brax_env():
    """examples/tiny_filter (made by `python -m experiments.first_filter`, quick preset): a first filter with
    no training at all; under 2 MB, its parts' hashes check, and it wraps the brax Dubins env."""
    import jax

    from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig
    from unisafe_jax.filter import load_filter
    from unisafe_jax.wrappers import BraxSafetyFilter

    d = EXAMPLE.parent / "tiny_filter"
    assert sum(p.stat().st_size for p in d.rglob("*") if p.is_file()) < 2 * 2**20
    flt = load_filter(d)
    assert flt.manifest["task"] == {"env": "dubins", "failure": "obstacle"}
    env = BraxSafetyFilter(DubinsEnv(DubinsEnvConfig(image_size=flt.obs_spec["image"][0][0])), flt)
    state = env.step(env.reset(jax.random.PRNGKey(0)), jax.nn.one_hot(1, 3))
    assert float(state.info["filter_allowed"] + state.info["filter_intervened"] + state.info["filter_halted"]) == 1.0
