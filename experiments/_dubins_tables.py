"""The Dubins experiments' outputs: the world-model table, mean ± std over seeds and its cells,
the floor line, results.json / results.md, and the rate sanity check the smoke tests run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments._dubins_pipeline import log
from unisafe_jax.io import write_json


def world_model_table(summaries: list[dict], seeds: list[int]) -> list[str]:
    """Markdown lines: per seed, the imagination probes and the failure head of a world-model
    summary (:func:`world_model_summary`), and every failure-head warning."""
    def at(d: dict | None, key: str, step: int, digits: int = 2) -> str:
        if not d or step not in d.get("steps", []):
            return "–"
        v = d[key][d["steps"].index(step)]
        return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"

    lines = ["", "World model, on the ID trajectories held out of its training (calibration + id_eval): "
             "open-loop imagination from the posterior at step 5. *Action response*: all-left vs all-right, "
             "sideways separation of the decoded car (imagined / true, m) and the share of starts with the "
             "true sign; *car error*: the trajectory's own actions, error where the imagined car is drawn "
             "vs a car standing still, and the share of imagined frames with no car; *pose R²*: a linear probe "
             "of the posterior features (fitted on the training trajectories), position (x, y) / heading "
             "(cos θ, sin θ).", "",
             "| Seed | L−R sep. @5 | L−R sep. @10 | sign acc. @10 | fwd @10 (true) | car err. @10 / still | "
             "car err. @20 / still | vanished @20 | pose R² | failure head B.Acc (train failures) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    warn = []
    for seed, s in zip(seeds, summaries):
        r, c, h = s.get("action_response"), s.get("car_error"), s.get("failure_head") or {}
        p = s.get("pose_probe") or {}
        pose = (f"{p['position_r2']:.2f} / {p['heading_r2']:.2f}" if p.get("position_r2") is not None
                and np.isfinite(p["position_r2"]) and np.isfinite(p["heading_r2"]) else "–")
        lines.append(f"| {seed} | {at(r, 'separation_m', 5)} / {at(r, 'true_separation_m', 5)} | "
                     f"{at(r, 'separation_m', 10)} / {at(r, 'true_separation_m', 10)} | {at(r, 'sign_accuracy', 10)} | "
                     f"{at(r, 'forward_m', 10)} ({at(r, 'true_forward_m', 10)}) | "
                     f"{at(c, 'error_m', 10)} / {at(c, 'still_m', 10)} | {at(c, 'error_m', 20)} / {at(c, 'still_m', 20)} | "
                     f"{at(c, 'vanished', 20)} | {pose} | {at({'steps': [0], 'b': [h.get('balanced_accuracy')]}, 'b', 0)} "
                     f"({h.get('train_failure_steps', '–')} of {h.get('train_steps', '–')} steps) |")
        warn += [f"- **Warning (seed {seed})**: {w}" for w in h.get("warnings", [])]
    return lines + ([""] + warn if warn else [])


def floor_line(floor: dict) -> str:
    a, b = floor["max_q"], floor["min_margin"]
    return (f"Floor (the ground truth's own Q* = V_gt(f(s, a)) on this grid): max_a Q* scores FPR {a['fpr']:.3f}, "
            f"B.Acc {a['balanced_accuracy']:.3f}; min(l, max_a Q*) FPR {b['fpr']:.3f}, B.Acc {b['balanced_accuracy']:.3f}. "
            "Columns marked ``min`` score min(l_z(z), max_a Q(z, a)) instead of the paper's max_a Q."
            + (f" No foresight (unsafe exactly inside the true failure set, V = l): FPR {c['fpr']:.3f}, "
               f"B.Acc {c['balanced_accuracy']:.3f} -- a value scoring no better has learnt where failures are, "
               "not what leads there." if (c := floor.get("failure_set")) else ""))


def summarize(per_seed: dict[str, list[dict]]) -> dict[str, dict]:
    """Mean ± std over seeds of every numeric metric, per method."""
    from unisafe_jax.metrics import mean_std

    return {m: mean_std(rows) for m, rows in per_seed.items()}


def fmt(ms: dict, key: str, digits: int = 3) -> str:
    if key not in ms:
        return "–"
    m, sd, n = ms[key]["mean"], ms[key]["std"], ms[key]["n"]
    if not np.isfinite(m):
        return "–"
    return f"{m:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{m:.{digits}f}"


def paper_fmt(v) -> str:
    return "–" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v)


def write_outputs(out: Path, results: dict, md: str) -> None:
    write_json(Path(out) / "results.json", results)
    (Path(out) / "results.md").write_text(md)
    log(f"wrote {Path(out) / 'results.json'} and {Path(out) / 'results.md'}")


def check_rates(results: dict) -> list[str]:
    """Names of rate-like entries outside [0, 1] (used by the smoke tests)."""
    bad = []
    rate_keys = {"tpr", "tnr", "fpr", "recall", "precision", "f1", "balanced_accuracy", "accuracy",
                 "safe_total", "safe_challenging", "safe_rate"}

    def walk(obj, path):
        if isinstance(obj, dict):
            for k, v in obj.items():
                if k in rate_keys and isinstance(v, (int, float)) and np.isfinite(v) and not 0.0 <= v <= 1.0:
                    bad.append(f"{path}.{k}={v}")
                walk(v, f"{path}.{k}")
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                walk(v, f"{path}[{i}]")
    walk(results, "results")
    return bad
