"""``benchmarks.bench_grid_uncertainty`` at smoke size: the pipeline's ensemble shape and every timed row."""

from benchmarks import bench_grid_uncertainty as bg
from unisafe_jax.io import read_json
from unisafe_jax.uncertainty.api import uncertainty_preset
from unisafe_jax.world_model import stoch_dim, world_model_preset


def test_the_benchmarked_ensemble_is_the_pipelines_and_every_row_is_timed(tmp_path):
    wm = world_model_preset("paper", (("image", (128, 128, 3), "uint8"),), 3)
    config, f_dim = bg.ensemble_config(bg.PRESETS["paper"])
    assert f_dim == stoch_dim(wm) + wm.deter and config.d_in == f_dim + 3 and config.d_out == wm.deter
    assert config.num_members == 10 and config.hidden_mults == tuple(uncertainty_preset("paper").hidden_mults)
    res = bg.main(["--preset", "smoke", "--chunks", "none,16", "--methods", "pairwise_cs", "--out", str(tmp_path)])
    saved = read_json(tmp_path / "bench_grid_uncertainty.json")
    rows = saved["rows"]
    assert rows[0]["part"] == "members_forward" and rows[0]["queries"] == 3 * 9 * 9 * 2
    scored = [(r["params"], r["batch"]) for r in rows[1:]]
    assert scored == [("device", None), ("device", 16), ("host", None), ("host", 16)]
    assert all(r["first_s"] > 0 and r["warm_median_s"] > 0 for r in rows) and res["preset"] == "smoke"
    # each row's scores against its method's first row (one shot here): equal within float32 rounding
    assert [r["reference_batch"] for r in rows[1:]] == [None] * 4
    assert rows[1]["bitwise_equal_to_reference"] and all(r["max_abs_diff_vs_reference"] < 1e-3 for r in rows[1:])


def test_bad_chunks_and_methods_are_named(tmp_path, capsys):
    import pytest

    for argv, msg in ((["--chunks", "512,abc"], "comma-separated positive ints"), (["--chunks", "0"], ">= 1"),
                      (["--methods", "density_z"], "not ensemble methods")):
        with pytest.raises(SystemExit):
            bg.main(["--preset", "smoke", "--out", str(tmp_path / "x"), *argv])
        assert msg in capsys.readouterr().err
