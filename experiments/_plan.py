"""Fit an experiment into a wall-clock budget (``--time-budget MINUTES``): a pure planner.

:func:`plan_budget` takes a rate table -- per stage, the preset's training length (``steps``), the
seconds one step costs with all of that stage's runs together (``step_s``: seeds, methods and
variants folded in), the seconds it costs whatever its length (``fixed_s``: compilation, and for
stages that do not train -- data, evaluation -- all of their work) and the multiple its length is
rounded down to (``quantum``: whole training chunks, so no second chunk length is compiled; a length
below one chunk is kept as it is, a single short chunk) -- and
a budget in seconds, and returns the plan: every training length scaled by **one common fraction**
``f = min(1, (budget (1 - margin) - elapsed - fixed) / sum(steps * step_s))``, so the ratios
between the stages stay the paper's (world model : ensemble : value function) and no stage runs
longer than its preset. The stages named in ``keep_full`` are the exception: they train their
preset length (counted as fixed work) when that costs at most ``keep_full_share`` (default a
quarter) of the training time the budget leaves -- so the other stages lose at most that share of
the length the common fraction would give them -- and the common fraction scales the rest; otherwise
every stage is scaled as above. The Dubins experiments keep the ensemble whole: on one H100 it is
4-8 % of a paper-size run, and the paper's score needs its length (RESULTS.md, ninth session: with
the world model fixed, log |JRD| at 1 500 of the paper's 30 000 steps flagged 0.36 of the in-band
grid states, at 30 000 0.86; our pairwise C-S score lost with length there). Data, encoding and
evaluation keep the preset's sizes (they are fixed work); the safety margin covers what the probe
does not time (plots, checkpoints, disk writes, rates that drift). A budget that cannot hold the fixed work, or leaves a stage fewer than its
``min_steps``, is refused by :class:`BudgetError` naming what does not fit.

The rate tables come from the ``--dry-run`` probes (``experiments._budget`` for the Dubins
experiments, ``experiments._budget_blocks`` for the block ones); :func:`rows_to_stages` turns a
probe's rows into the planner's input.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

DEFAULT_MARGIN = 0.15


class BudgetError(ValueError):
    """The budget cannot hold the run (the message names what does not fit)."""


@dataclasses.dataclass(frozen=True)
class StageRate:
    """One row of the rate table (see the module docstring)."""

    name: str
    steps: int = 0            # the preset's training length; 0: a stage that does not train
    step_s: float = 0.0       # seconds per step, all of the stage's runs together
    fixed_s: float = 0.0      # seconds whatever the length (compilation; all of a non-training stage)
    quantum: int = 1          # scaled lengths of at least one quantum are multiples of it (whole chunks)
    min_steps: int = 1        # fewer steps than this: the budget is refused

    def __post_init__(self):
        if self.steps < 0 or self.step_s < 0 or self.fixed_s < 0 or self.quantum < 1 or self.min_steps < 1:
            raise ValueError(f"stage {self.name!r}: steps, step_s, fixed_s must be >= 0, quantum and min_steps >= 1")
        if not all(math.isfinite(v) for v in (self.step_s, self.fixed_s)):
            raise ValueError(f"stage {self.name!r}: non-finite rate {self.step_s}, {self.fixed_s}")


def plan_budget(stages: Sequence[StageRate], budget_s: float, margin: float = DEFAULT_MARGIN,
                elapsed_s: float = 0.0, keep_full: Sequence[str] = (), keep_full_share: float = 0.25) -> dict:
    """The plan (a JSON-able dict) of ``stages`` inside ``budget_s`` seconds; see the module docstring.

    Returns ``budget_s``, ``margin``, ``elapsed_s`` (already spent, e.g. by the probe), ``usable_s``,
    ``fraction`` (the common scale of the scaled stages, <= 1), ``steps`` {stage: length} and
    ``preset_steps`` of the training stages, ``kept_full`` (the ``keep_full`` stages that kept their
    preset length while others were cut; empty when none did or every stage runs whole),
    ``seconds`` {stage: planned seconds} and ``planned_s`` (their sum)."""
    names = [s.name for s in stages]
    if isinstance(keep_full, str):   # one stage name, not its characters
        keep_full = (keep_full,)
    unknown = sorted(set(keep_full) - set(names))
    if unknown:
        raise ValueError(f"keep_full names no stage of the plan: {unknown} (stages: {names})")
    if not 0.0 <= keep_full_share <= 1.0:
        raise ValueError(f"keep_full_share must be in [0, 1], got {keep_full_share}")
    keep = {s.name for s in stages if s.name in set(keep_full) and s.steps > 0}
    try:
        whole, refused = _common_plan(stages, budget_s, margin, elapsed_s), None
    except BudgetError as err:   # e.g. a kept stage cut below its minimum: keeping it whole may still fit
        whole, refused = None, err
    plan = None
    if keep and (whole is None or whole["fraction"] < 1.0):
        kept_s = sum(s.steps * s.step_s for s in stages if s.name in keep)
        training_s = budget_s * (1.0 - margin) - elapsed_s - sum(s.fixed_s for s in stages)
        if kept_s <= keep_full_share * training_s:
            as_fixed = [StageRate(s.name, 0, 0.0, s.fixed_s + s.steps * s.step_s) if s.name in keep else s
                        for s in stages]
            try:
                plan = _common_plan(as_fixed, budget_s, margin, elapsed_s)
            except BudgetError:  # the kept stages whole do not fit: the common fraction for all
                pass
    if plan is None:
        if refused is not None:
            raise refused
        return whole
    train = [s for s in stages if s.steps > 0]
    plan["steps"] = {s.name: (s.steps if s.name in keep else plan["steps"][s.name]) for s in train}
    plan["preset_steps"] = {s.name: s.steps for s in train}
    plan["kept_full"] = [s.name for s in train if s.name in keep]
    return plan


def _common_plan(stages: Sequence[StageRate], budget_s: float, margin: float, elapsed_s: float) -> dict:
    """:func:`plan_budget` without ``keep_full``: one common fraction for every training stage."""
    if not (math.isfinite(budget_s) and budget_s > 0):
        raise BudgetError(f"the time budget must be a positive number of seconds, got {budget_s}")
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"margin must be in [0, 1), got {margin}")
    usable = budget_s * (1.0 - margin) - elapsed_s
    fixed = {s.name: s.fixed_s for s in stages}
    fixed_total = sum(fixed.values())
    if fixed_total > usable:
        parts = ", ".join(f"{k} {v / 60:.1f} min" for k, v in sorted(fixed.items(), key=lambda kv: -kv[1]) if v > 0)
        raise BudgetError(
            f"a time budget of {budget_s / 60:.1f} min ({usable / 60:.1f} min after the {100 * margin:.0f} % safety "
            f"margin{f' and {elapsed_s / 60:.1f} min already spent' if elapsed_s else ''}) cannot hold the work that does "
            f"not shrink with the training lengths: {parts} = {fixed_total / 60:.1f} min. Give at least "
            f"{(fixed_total + elapsed_s) / (1 - margin) / 60:.1f} min, or smaller data / evaluation sizes.")
    train = [s for s in stages if s.steps > 0]
    full = sum(s.steps * s.step_s for s in train)
    frac = 1.0 if full <= 0 else min(1.0, (usable - fixed_total) / full)
    steps, seconds = {}, {}
    for s in stages:
        if s.steps > 0:
            raw = int(math.floor(frac * s.steps + 1e-6))   # 0.05 * 1000 is 49.99...: 50
            n = s.steps if frac >= 1.0 else (raw if raw < s.quantum else raw // s.quantum * s.quantum)
            if n < s.min_steps:
                need = fixed_total + elapsed_s + s.min_steps / s.steps * full
                raise BudgetError(
                    f"a time budget of {budget_s / 60:.1f} min leaves {(usable - fixed_total) / 60:.2f} min for training "
                    f"(fraction {frac:.4f} of the preset's lengths): stage {s.name!r} would get {raw} of its "
                    f"{s.steps} steps, fewer than its minimum {s.min_steps}. Give at least "
                    f"{need / (1 - margin) / 60:.1f} min.")
            steps[s.name] = n
            seconds[s.name] = s.fixed_s + n * s.step_s
        else:
            seconds[s.name] = s.fixed_s
    return {"budget_s": float(budget_s), "margin": float(margin), "elapsed_s": float(elapsed_s),
            "usable_s": float(usable), "fraction": float(frac), "steps": steps,
            "preset_steps": {s.name: s.steps for s in train}, "kept_full": [], "seconds": seconds,
            "planned_s": float(sum(seconds.values()))}


def rows_to_stages(rows: Mapping[str, dict], quanta: Mapping[str, int] | None = None) -> list[StageRate]:
    """A probe's rows (``steps``, ``fixed_s``, ``seconds``; rows without ``steps`` or with
    ``trains: False`` are fixed work) -> :class:`StageRate` list (``total*`` rows are skipped)."""
    quanta = dict(quanta or {})
    out = []
    for name, r in rows.items():
        if name.startswith("total"):
            continue
        fixed = float(r.get("fixed_s", r.get("compile_s", 0.0)))
        steps = int(r.get("steps", 0)) if r.get("trains", "steps" in r) else 0
        if steps > 0:
            out.append(StageRate(name, steps, max(0.0, float(r["seconds"]) - fixed) / steps, fixed,
                                 int(quanta.get(name, r.get("quantum", 1)))))
        else:
            out.append(StageRate(name, 0, 0.0, float(r["seconds"])))
    return out


def plan_table(plan: dict) -> str:
    """The plan as printed before a budgeted run."""
    lines = [f"Time budget {plan['budget_s'] / 60:.1f} min ({100 * plan['margin']:.0f} % margin"
             + (f", {plan['elapsed_s']:.0f} s spent probing" if plan["elapsed_s"] else "")
             + f"): training lengths x {plan['fraction']:.3f} of the preset's"
             + "".join(f", {k} kept whole" for k in plan.get("kept_full", []))
             + f"; planned {plan['planned_s'] / 60:.1f} min "
             f"of {plan['usable_s'] / 60:.1f} usable."]
    for name, sec in plan["seconds"].items():
        if name in plan["steps"]:
            lines.append(f"  {name:14s} {plan['steps'][name]:>8d} of {plan['preset_steps'][name]:>8d} steps  {sec:7.0f} s")
        else:
            lines.append(f"  {name:14s} {'(fixed)':>25s}  {sec:7.0f} s")
    return "\n".join(lines)


def departure_line(plan: dict, labels: Mapping[str, str] | None = None) -> str:
    """The results.md line recording what the budget changed."""
    labels = dict(labels or {})
    changed = ", ".join(f"{labels.get(k, k)} {n} of {plan['preset_steps'][k]} steps" for k, n in plan["steps"].items())
    kept = [labels.get(k, k) for k in plan.get("kept_full", [])]
    scaled = ("the training lengths are" if not kept else
              f"the {' and the '.join(kept)} kept at {'its' if len(kept) == 1 else 'their'} preset length, "
              "the other training lengths are")
    return (f"Departure (`--time-budget {plan['budget_s'] / 60:g}`): {scaled} {plan['fraction']:.3f} "
            f"of the preset's ({changed}), chosen from rates measured on this device so the run fits the budget; "
            "data, evaluation and every other size are the preset's.")


__all__ = ["BudgetError", "StageRate", "plan_budget", "rows_to_stages", "plan_table", "departure_line"]


# --- the plan of a run, measured once and kept under --out ----------------------------------------

SIZE_FIELDS = {"world_model": "wm_steps", "uncertainty": "uq_steps", "reachability": "reach_updates"}
PLAN_FILE = "time_budget.json"


def scaled_sizes(sizes, plan: dict):
    """``sizes`` (a Sizes dataclass with ``wm_steps`` / ``uq_steps`` / ``reach_updates``) with the
    plan's training lengths."""
    return dataclasses.replace(sizes, **{SIZE_FIELDS[k]: int(n) for k, n in plan["steps"].items() if k in SIZE_FIELDS})


def budget_plan(out, key: dict, budget_min: float, probe, margin: float = DEFAULT_MARGIN, log=print,
                started: float | None = None, keep_full: Sequence[str] = ()) -> dict:
    """The plan of a budgeted run, kept in ``out/time_budget.json``: the measured rates
    (``probe() -> estimate``) are reused while ``key`` (experiment, preset, seeds, sizes, device) is
    unchanged, and so is the plan of each budget already planned -- a resumed run must get the same
    lengths, or its cached stages and checkpoints would not match. A new budget is planned from the
    kept rates (:func:`plan_budget`; the time since ``started`` counted as spent, the probe's own
    time included when it ran). Returns ``{"key", "plan", "estimate", "measured"}``."""
    import time
    from pathlib import Path

    from unisafe_jax.io import read_json, to_jsonable, write_json

    path = Path(out) / PLAN_FILE
    key = to_jsonable(key)
    saved = None
    if path.exists():
        try:
            saved = read_json(path)
        except ValueError:
            saved = None
        if saved is not None and saved.get("key") != key:
            log(f"time budget: {path} was measured for another configuration; measuring again")
            saved = None
    name = f"{float(budget_min):g} min, margin {float(margin):g}"
    if saved is not None and name in saved.get("plans", {}):
        log(f"time budget: reusing the plan for {name} in {path} (delete the file to re-measure)")
        return {"key": key, "plan": saved["plans"][name], "estimate": saved["estimate"], "measured": saved["measured"]}
    if saved is None:
        saved = {"key": key, "estimate": probe(), "plans": {},
                 "measured": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
    else:
        log(f"time budget: planning {name} from the rates measured {saved['measured']} ({path})")
    elapsed = 0.0 if started is None else time.perf_counter() - started
    plan = plan_budget(rows_to_stages(saved["estimate"]["rows"]), 60.0 * budget_min, margin, elapsed, keep_full)
    saved["plans"][name] = plan
    write_json(path, saved)
    return {"key": key, "plan": plan, "estimate": saved["estimate"], "measured": saved["measured"]}
