"""The README's "Using the pieces" example runs as written: dataset -> world model -> uncertainty
-> calibrated eps_hat -> value -> filter -> one decision, in one process, no CLI, no directories."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> str:
    text = README.read_text()
    section = text[text.index("## Using the pieces"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_example_runs(capsys):
    code = readme_example()
    assert "W.fit(" in code and "U.fit(" in code and "R.fit(" in code and "SafetyFilter.from_parts" in code
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)   # noqa: S102 -- the README's own code
    out = capsys.readouterr().out
    assert "eps_hat" in out and "executed" in out
    u, info, a_exec = scope["u"], scope["info"], scope["a_exec"]
    assert u.epsilon_hat is not None and 0.0 <= u.report["fpr_id"] <= 1.0
    decided = [bool(info[k][0]) for k in ("allowed", "intervened", "halted")]
    assert sum(decided) == 1                                    # exactly one branch
    from unisafe_jax.filter import HALT_ACTION
    assert int(a_exec[0]) in (HALT_ACTION, 0, 1, 2)
    # the "Several devices" block runs in the same session, as written (it uses config, key, data)
    from tests.test_readme_snippets import python_blocks
    block = next(b for b in python_blocks() if "data_parallel" in b)
    before = scope["model"]
    exec(compile(block, str(README), "exec"), scope)   # noqa: S102
    assert scope["model"] is not before and scope["model"].metrics["train_steps"] > 0
