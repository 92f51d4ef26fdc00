"""Nothing in the library or the experiments unpickles a file: a saved dataset, checkpoint or filter
from someone else cannot run code when loaded."""

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("src", "experiments", "examples", "benchmarks") for p in (ROOT / d).rglob("*.py")]


def test_no_pickle_and_no_np_load_without_allow_pickle_false():
    bad = []
    for p in SOURCES:
        text = p.read_text()
        for m in re.finditer(r"(pickle\.loads?\(|allow_pickle\s*=\s*True|np\.load\((?![^)]*allow_pickle=False))", text):
            bad.append(f"{p.relative_to(ROOT)}: {m.group(0)}")
    assert not bad, bad


def test_an_object_array_is_refused(tmp_path):
    from unisafe_jax.uncertainty.ensemble import EnsembleConfig, init_ensemble, load_ensemble, save_ensemble
    import jax

    cfg = EnsembleConfig(num_members=2, d_in=4, d_out=3, hidden_mults=(1,))
    save_ensemble(tmp_path, init_ensemble(cfg, jax.random.PRNGKey(0)), cfg)
    np.savez(tmp_path / "ensemble_params.npz", evil=np.array([object()], dtype=object))
    with pytest.raises(ValueError, match="pickle"):
        load_ensemble(tmp_path)
