"""The one host training loop every trainer runs: jitted chunks, progress, metrics, checkpoints.

A trainer supplies a pytree ``state`` holding its step count and a ``chunk_fn(state, n) ->
(state, metrics)`` that runs ``n`` steps inside one jitted ``lax.scan`` (or, where XLA:CPU is
slow inside loops, a host loop of one jitted step). :func:`run_loop` calls it until the state's
step reaches ``total_steps``, with

* a tqdm progress bar (``progress``) and a ``progress_fn(row)`` callback per chunk,
* metrics: one JSON line per chunk in ``workdir/metrics.jsonl`` (and TensorBoard scalars in
  ``workdir/tensorboard`` when ``tensorboard=True`` and ``tensorboardX`` is installed),
* orbax checkpoints in ``workdir/checkpoints`` with **one resume rule**: a call with a workdir that
  holds checkpoints continues from the newest one (the metrics log is cut back to it), and a
  checkpoint is written when ``checkpoint_every_steps`` steps or ``checkpoint_every_s`` seconds
  have passed since the last, and always after the final chunk,
* a ``FloatingPointError`` naming the step when any metric is not finite.

Chunks are ``min(chunk_steps, total_steps - step)`` long; a trainer whose step advances by more
than one per iteration (``DDQNConfig.updates_per_step``) converts inside ``chunk_fn``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np


@dataclasses.dataclass
class LoopResult:
    """What :func:`run_loop` reports besides the final state."""

    steps: int                   # the state's step count at the end
    resumed_from: int            # step restored from a checkpoint (0: a fresh start)
    seconds: float               # wall time of this call's chunks, compilation included
    steps_per_second: float      # this call's steps / seconds, the first (compiling) chunk left out
    history: list[dict]          # one row per chunk (after a resume: the logged rows up to it, then this call's)


def state_step(state: Any) -> int:
    """The step count of a training state: ``state.step``, ``state["step"]`` or ``state.updates``
    (the largest entry for a state stacked over seeds)."""
    for get in (lambda s: s.step, lambda s: s["step"], lambda s: s.updates):
        try:
            return int(np.max(np.asarray(jax.device_get(get(state)))))
        except (AttributeError, KeyError, TypeError):
            continue
    raise TypeError(f"cannot find the step count of a {type(state).__name__} (need .step, ['step'] or .updates)")


def _read_log(path: Path, upto: int) -> list[dict]:
    """Rows with ``step <= upto`` (later ones were written after the checkpoint we resume from);
    a line cut by a kill is dropped. The file is rewritten with the kept rows."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get("step", 0) <= upto:
            rows.append(row)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return rows


def _scalars(metrics: Any) -> dict[str, float]:
    metrics = jax.device_get(metrics)
    if not isinstance(metrics, dict):
        return {"loss": float(np.mean(np.asarray(metrics)))}
    return {k: float(np.mean(np.asarray(v))) for k, v in metrics.items()}


def _tensorboard(workdir: Path | None, enabled: bool):
    if not enabled or workdir is None:
        return None
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(workdir / "tensorboard"))


def run_loop(state: Any, chunk_fn: Callable[[Any, int], tuple[Any, Any]], total_steps: int, chunk_steps: int, *,
             workdir: str | Path | None = None, progress: bool = True, desc: str = "train",
             progress_fn: Callable[[dict], None] | None = None, checkpoint_every_s: float | None = 120.0,
             checkpoint_every_steps: int | None = None, keep_checkpoints: int = 2, stop_after: int | None = None,
             tensorboard: bool = False, postfix: tuple[str, ...] = ("loss",)) -> tuple[Any, LoopResult]:
    """Train ``state`` to ``total_steps`` in chunks (see the module docstring) -> (state, LoopResult).

    ``state`` is the fresh state; with a ``workdir`` holding checkpoints it is replaced by the newest
    one (so it only needs the right structure). ``stop_after`` ends the loop after that many chunks
    (a deterministic stand-in for a killed run, used by the resume tests).
    """
    from tqdm.auto import tqdm

    from unisafe_jax.checkpoints import checkpoint_manager, restore_state, save_state

    if total_steps < 0 or chunk_steps < 1:
        raise ValueError(f"run_loop needs total_steps >= 0 and chunk_steps >= 1, got {total_steps}, {chunk_steps}")
    mngr, log_path, history, resumed = None, None, [], 0
    if workdir is not None:
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        mngr = checkpoint_manager(workdir / "checkpoints", keep_checkpoints)
        restored = restore_state(mngr, state)
        if restored is not None:
            state = restored
            resumed = state_step(state)
        log_path = workdir / "metrics.jsonl"
        history = _read_log(log_path, resumed)
    writer = _tensorboard(workdir, tensorboard)
    step = start = state_step(state)
    bar = tqdm(total=total_steps, initial=step, desc=desc, disable=not progress, dynamic_ncols=True, leave=False)
    t_start = time.perf_counter()
    last_save_t, last_save_step = t_start, step
    timed_steps, timed_seconds, n_chunks = 0, 0.0, 0
    try:
        while step < total_steps:
            n = min(chunk_steps, total_steps - step)
            t0 = time.perf_counter()
            state, metrics = chunk_fn(state, n)
            row = _scalars(metrics)
            new_step = state_step(state)
            dt = time.perf_counter() - t0
            if n_chunks > 0:
                timed_steps, timed_seconds = timed_steps + (new_step - step), timed_seconds + dt
            n_chunks += 1
            if new_step <= step:
                raise RuntimeError(f"{desc}: a chunk of {n} steps did not advance the step count ({step})")
            step = new_step
            if not all(np.isfinite(v) for v in row.values()):
                raise FloatingPointError(f"{desc}: non-finite training metrics at step {step}: {row}")
            row = {"step": step, **row, "seconds": dt, "elapsed_s": time.perf_counter() - t_start}
            history.append(row)
            if log_path is not None:
                with open(log_path, "a") as f:
                    f.write(json.dumps(row) + "\n")
            if writer is not None:
                for k, v in row.items():
                    if k != "step":
                        writer.add_scalar(f"{desc}/{k}", v, step)
            if mngr is not None:
                due_steps = checkpoint_every_steps is not None and step - last_save_step >= checkpoint_every_steps
                due_time = checkpoint_every_s is not None and time.perf_counter() - last_save_t >= checkpoint_every_s
                if step >= total_steps or due_steps or due_time:
                    save_state(mngr, step, state)
                    last_save_t, last_save_step = time.perf_counter(), step
            bar.update(n)
            bar.set_postfix({k: f"{row[k]:.3g}" for k in postfix if k in row})
            if progress_fn is not None:
                progress_fn(row)
            if stop_after is not None and n_chunks >= stop_after:
                break
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        if mngr is not None:
            mngr.close()
    seconds = time.perf_counter() - t_start
    rate = timed_steps / timed_seconds if timed_seconds > 0 else (
        (step - start) / seconds if seconds > 0 and step > start else float("nan"))
    return state, LoopResult(steps=step, resumed_from=resumed, seconds=seconds, steps_per_second=rate,
                             history=history)


__all__ = ["run_loop", "LoopResult", "state_step"]
