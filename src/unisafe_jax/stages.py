"""Cached pipeline stages: recompute a stage only when its configuration changes.

An experiment is a chain of stages (ground truth -> dataset -> world model -> uncertainty ->
reachability -> evaluation). Each stage writes into its own directory ``out/<name>/`` and, once it
has finished, a ``stage.json`` holding the configuration, its hash, the wall-clock and the stage's
summary. A later run with the same configuration (including the hashes of the stages it depends
on) reuses the directory; a different configuration wipes it and recomputes -- or, for tools that
only read a run (``on_mismatch="error"``), stops with :class:`StageMismatchError` and touches nothing.
A stage that was interrupted has no ``stage.json`` and is recomputed (its own checkpoints, if any, let
it resume).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from unisafe_jax.io import read_json, to_jsonable, write_json

STAGE_FILE = "stage.json"


def config_hash(config: Mapping[str, Any]) -> str:
    """A short, stable hash of a JSON-able configuration."""
    text = json.dumps(to_jsonable(dict(config)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


ON_MISMATCH = ("recompute", "error")


class StageMismatchError(RuntimeError):
    """A stage of another configuration (finished, unfinished or unreadable) is in the way and was left
    as it is (``run_stage(on_mismatch="error")``)."""


_WAY_OUT = ("Pass the options the run was made with, point --out at a new directory, or let the tool "
            "recompute the stage (the run-reading tools: --recompute-changed).")


def config_differences(old: Any, new: Any, path: str = "") -> list[str]:
    """``"a.b: OLD -> NEW"`` for every leaf where two JSON-able configurations differ."""
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out = []
        for k in sorted(set(old) | set(new), key=str):
            sub = f"{path}.{k}" if path else str(k)
            if k not in old:
                out.append(f"{sub}: (absent) -> {new[k]!r}")
            elif k not in new:
                out.append(f"{sub}: {old[k]!r} -> (absent)")
            else:
                out += config_differences(old[k], new[k], sub)
        return out
    return [] if old == new else [f"{path or '(config)'}: {old!r} -> {new!r}"]


def run_stage(out: Path, name: str, config: Mapping[str, Any],
              fn: Callable[[Path], Mapping[str, Any]], log: Callable[[str], None] = print,
              resume_partial: bool = False, on_mismatch: str = "recompute") -> dict[str, Any]:
    """Run ``fn(stage_dir)`` unless ``out/name`` already holds a finished run of ``config``.

    ``fn`` returns a JSON-able summary. Returns the stage record: ``name``, ``config``, ``hash``,
    ``seconds`` (of the run that produced it), ``cached`` (True when reused), ``summary``, ``dir``.
    With ``resume_partial`` an unfinished directory of the same hash is kept (so a stage with its
    own checkpoints resumes); otherwise it is wiped. A *finished* stage of another configuration is
    wiped and recomputed (``on_mismatch="recompute"``, the experiments' own runs) or left untouched
    with a :class:`StageMismatchError` naming what differs (``"error"``: tools that read a run; also
    for an unfinished stage of another configuration and an unreadable ``stage.json``).
    """
    if on_mismatch not in ON_MISMATCH:
        raise ValueError(f"on_mismatch must be one of {ON_MISMATCH}, got {on_mismatch!r}")
    stage_dir = Path(out) / name
    h = config_hash(config)
    record_path = stage_dir / STAGE_FILE
    refuse = on_mismatch == "error"
    if record_path.exists():
        try:
            record = read_json(record_path)
        except ValueError:
            record = None
        if not isinstance(record, dict):
            if refuse:
                raise StageMismatchError(f"{record_path} is unreadable; the stage was left as it is. "
                                         f"{_WAY_OUT}")
            record = None
        if record is not None and record.get("hash") == h and record.get("complete"):
            log(f"[{name}] cached ({h}), skipping")
            return {**record, "cached": True, "dir": str(stage_dir)}
        if refuse:
            diff = config_differences(record.get("config", {}), to_jsonable(dict(config)))
            shown = "; ".join(diff[:8]) + (f"; ... ({len(diff) - 8} more)" if len(diff) > 8 else "")
            why = ("only the stage's code revision differs: the run was made by another version of this code"
                   if diff and all(d.startswith("rev:") for d in diff) else "")
            raise StageMismatchError(
                f"{stage_dir} holds a finished stage of another configuration ({shown or 'hash differs'})"
                f"{'; ' + why if why else ''}; it was left as it is. {_WAY_OUT}")
        log(f"[{name}] configuration changed, recomputing")
        shutil.rmtree(stage_dir)
    partial_marker = stage_dir / ".hash"
    if stage_dir.exists():
        same = partial_marker.exists() and partial_marker.read_text().strip() == h
        if not (resume_partial and same):
            if refuse and any(stage_dir.iterdir()):
                raise StageMismatchError(
                    f"{stage_dir} holds an unfinished stage of another configuration (its checkpoints, if any, "
                    f"resume only under that configuration); it was left as it is. {_WAY_OUT}")
            shutil.rmtree(stage_dir)
    stage_dir.mkdir(parents=True, exist_ok=True)
    partial_marker.write_text(h + "\n")
    log(f"[{name}] running ({h})")
    t0 = time.perf_counter()
    summary = fn(stage_dir)
    seconds = time.perf_counter() - t0
    record = {"name": name, "hash": h, "config": to_jsonable(dict(config)), "seconds": seconds,
              "complete": True, "summary": to_jsonable(dict(summary or {}))}
    write_json(record_path, record)
    log(f"[{name}] done in {seconds:.1f} s")
    return {**record, "cached": False, "dir": str(stage_dir)}


class StageCache:
    """A chain of cached stages under ``out/stages`` that keeps each stage's object in memory.

    ``_stage(name, config, fn, load)`` runs ``fn(dir) -> (summary, object)`` through
    :func:`run_stage` (``config`` extended with the subclass's ``rev``: bump it when a stage's
    computation changes without its configuration changing); a cached stage's object comes from
    ``load(dir)``; an interrupted stage of the same configuration is resumed in its directory (its
    checkpoints kept), one of another configuration wiped (a finished one too, unless
    ``on_mismatch = "error"``: then :class:`StageMismatchError`, nothing touched). Returns the stage record (``name``, ``dir``, ``hash``, ``summary``, ``cached``);
    ``obj(record)`` is the object, ``stage_seconds()`` the wall-clock per stage."""

    rev: int = 0
    on_mismatch: str = "recompute"   # "error": never wipe a finished stage of another configuration (run_stage)

    def __init__(self, out, log: Callable[[str], None] = print):
        self.out = Path(out)
        self.log = log
        self.records: dict[str, dict] = {}
        self.objects: dict[str, Any] = {}

    def _stage(self, name: str, config: Mapping[str, Any], fn, load=None) -> dict:
        config = {**config, "rev": self.rev}
        made = {}

        def run(d):
            summary, obj = fn(Path(d))
            made["obj"] = obj
            return summary
        # resume_partial: an interrupted stage of the same configuration keeps its directory, so its
        # trainer resumes from the checkpoints there (run_loop) instead of starting over
        rec = run_stage(self.out / "stages", name, config, run, log=self.log, resume_partial=True,
                        on_mismatch=self.on_mismatch)
        self.records[name] = rec
        if "obj" in made:
            self.objects[name] = made["obj"]
        elif load is not None:
            self.objects[name] = load(Path(rec["dir"]))
        rec["name"] = name
        return rec

    def obj(self, rec: dict):
        return self.objects[rec["name"]]

    def stage_seconds(self) -> dict[str, float]:
        return {k: float(v["seconds"]) for k, v in self.records.items()}
