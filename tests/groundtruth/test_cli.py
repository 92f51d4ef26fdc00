"""experiments.dubins_groundtruth writes the files and keys issue 2 specifies."""

import numpy as np
import pytest

from unisafe_jax.io import read_json


def test_groundtruth_cli(tmp_path):
    from experiments.dubins_groundtruth import main
    main(["--preset", "smoke", "--failure", "obstacle_rect", "--grid", "9", "--refine", "1,1", "--out", str(tmp_path)])
    j = read_json(tmp_path / "groundtruth.json")
    for k in ("solve_seconds", "iterations", "grid", "failure", "safe_fraction"):
        assert k in j
    assert j["grid"] == [9, 9, 9] and j["failure"] == "obstacle_rect" and 0 < j["safe_fraction"] < 1
    with np.load(tmp_path / "groundtruth.npz") as f:
        assert f["value"].shape == (9, 9, 9) and f["x"].shape == (9,) and f["theta"].shape == (9,)
    assert (tmp_path / "value_slices.png").stat().st_size > 1000


@pytest.mark.parametrize("argv", [["--grid", "2"], ["--failure", "lava"], ["--refine", "x"]])
def test_groundtruth_cli_rejects(tmp_path, argv):
    from experiments.dubins_groundtruth import main
    with pytest.raises(SystemExit):
        main(["--preset", "smoke", "--out", str(tmp_path)] + argv)
