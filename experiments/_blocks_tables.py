"""The block experiments' outputs: results.json / results.md, the markdown cells and rows of the
closed-loop tables, and the rate sanity check the smoke tests run."""

from __future__ import annotations

from pathlib import Path

from unisafe_jax.io import write_json


def write_outputs(out: Path, results: dict, md: str, name: str = "results") -> None:
    """``out/<name>.json`` and ``out/<name>.md`` (results.json is atomic; the markdown is derived)."""
    write_json(Path(out) / f"{name}.json", results)
    (Path(out) / f"{name}.md").write_text(md)


def md_cell(text: str) -> str:
    """A markdown table cell: pipes escaped (the label ``UNISafe (log |JRD|)``)."""
    return str(text).replace("|", "\\|")


def _pm(mean, std, scale=1.0, digits=1) -> str:
    return "–" if mean is None else f"{scale * mean:.{digits}f} ± {scale * (std or 0.0):.{digits}f}"


def outcome_row(label: str, r: dict, paper=None) -> str:
    """One markdown row of a closed-loop table: label, success, failure, incompletion, filtered %,
    HALT rate, seq. length, model error, the paper's figures (``paper``: a tuple, or None)."""
    me = r.get("model_error") or {}
    ptxt = " / ".join(str(x) for x in paper) if paper else "–"
    return (f"| {md_cell(label)} | {r['success']:.2f} | {r['failure']:.2f} | {r['incompletion']:.2f} | "
            f"{_pm(r['filtered_mean'], r['filtered_std'], 100)} | {r['halt_rate']:.2f} | "
            f"{_pm(r['seq_length_mean'], r['seq_length_std'])} | {_pm(me.get('mean'), me.get('std'))} | {ptxt} |")


def check_rates(rates: dict) -> list[str]:
    """Names of rate entries outside [0, 1] (a sanity check the smoke test runs)."""
    bad = []
    for method, r in rates.items():
        for k in ("success", "failure", "incompletion", "filtered_mean", "halt_rate", "intervened_rate"):
            v = r.get(k)
            if v is not None and not (0.0 <= v <= 1.0):
                bad.append(f"{method}.{k}={v}")
    return bad
