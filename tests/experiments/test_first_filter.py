"""experiments.first_filter (issue 31): the documented one-command first filter, at smoke size, saves a
filter that loads, records its task and data, and wraps the brax Dubins env."""

import json

import jax


def test_first_filter_smoke_makes_a_loadable_filter(tmp_path):
    from experiments import first_filter
    from unisafe_jax.envs.dubins_brax import DubinsEnv, DubinsEnvConfig
    from unisafe_jax.filter import load_filter
    from unisafe_jax.wrappers import BraxSafetyFilter

    summary = first_filter.main(["--preset", "smoke", "--out", str(tmp_path / "ff")])
    flt = load_filter(tmp_path / "ff" / "filter")
    man = flt.manifest
    assert man["task"] == {"env": "dubins", "failure": "obstacle"} and len(man["data_fingerprint"]) == 64
    assert flt.obs_spec["image"][0] == (16, 16, 3)
    env = BraxSafetyFilter(DubinsEnv(DubinsEnvConfig(image_size=16)), flt)
    state = env.step(env.reset(jax.random.PRNGKey(0)), jax.nn.one_hot(1, 3))
    assert float(state.info["filter_allowed"] + state.info["filter_intervened"] + state.info["filter_halted"]) == 1.0
    assert json.loads((tmp_path / "ff" / "first_filter.json").read_text())["seconds"] == summary["seconds"]
