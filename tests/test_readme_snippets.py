"""Every python block of the README runs as written (issue 31): the "Using the pieces" and "Several
devices" blocks in tests/test_readme_example.py, the wrapper blocks here, from the repository root (they
load the toy filter shipped in examples/tiny_filter)."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_every_readme_block_is_run_by_a_test():
    blocks = python_blocks()
    kinds = ["SafetyFilter.from_parts" in b and "R.fit(" in b or "data_parallel" in b or "BraxSafetyFilter" in b
             or "GymVectorSafetyFilter" in b for b in blocks]
    assert len(blocks) == 4 and all(kinds), "a README python block that no test runs"


@pytest.mark.parametrize("marker", ["BraxSafetyFilter", "GymVectorSafetyFilter"])
def test_readme_wrapper_blocks_run_as_written(monkeypatch, capsys, marker):
    if marker.startswith("Gym"):
        pytest.importorskip("gymnasium")
    block = next(b for b in python_blocks() if marker in b)
    monkeypatch.chdir(README.parent)
    scope: dict = {}
    exec(compile(block, str(README), "exec"), scope)   # noqa: S102 -- the README's own code
    # mujoco-mjx >= 4 prints "Failed to import warp..." to stdout on import when the optional
    # warp backend is absent: not the snippet's output
    lines = [ln for ln in capsys.readouterr().out.strip().splitlines() if not ln.startswith("Failed to import")]
    assert len(lines) == 5 and lines[-1].startswith("4 ")
