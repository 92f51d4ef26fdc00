"""Host loop around jitted ``lax.scan`` chunks: progress bar, JSONL log, orbax checkpoints.

Used by the ensemble and the flow trainers. ``chunk_fn(state, num_steps) -> (state, losses)``
must be a jitted function of a pytree state holding an integer ``step`` field.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from unisafe_jax.checkpoints import checkpoint_manager, restore_state, save_state


def _manager(ckpt_dir: Path):
    return checkpoint_manager(ckpt_dir)


def restore_latest(ckpt_dir: Path, template: Any) -> Any | None:
    """The newest checkpoint in ``ckpt_dir`` restored into the structure of ``template``."""
    if not Path(ckpt_dir).is_dir():
        return None
    mgr = _manager(Path(ckpt_dir))
    try:
        return restore_state(mgr, template)
    finally:
        mgr.close()


def run_chunks(state: Any, chunk_fn: Callable, total_steps: int, chunk_steps: int,
               out_dir: str | Path | None = None, progress: bool = True, desc: str = "train",
               ) -> tuple[Any, dict[str, Any]]:
    """Run ``chunk_fn`` until ``state.step == total_steps``; resume from ``out_dir/checkpoints``.

    Returns the final state and metrics: ``loss_per_chunk`` (mean loss of every chunk run in
    this call), ``final_loss``, ``resumed_from_step``, ``seconds``.
    """
    if total_steps < 0 or chunk_steps < 1:
        raise ValueError(f"need total_steps >= 0 and chunk_steps >= 1, got {total_steps}, {chunk_steps}")
    mgr = None
    log_file = None
    resumed = 0
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        restored = restore_latest(out_dir / "checkpoints", state)
        if restored is not None:
            state = restored
            resumed = int(state.step)
        mgr = _manager(out_dir / "checkpoints")
        log_file = open(out_dir / "train_log.jsonl", "a")
    from tqdm.auto import tqdm

    start = int(state.step)
    bar = tqdm(total=total_steps, initial=start, desc=desc, disable=not progress, leave=False)
    losses = []
    t0 = time.perf_counter()
    try:
        while int(state.step) < total_steps:
            n = min(chunk_steps, total_steps - int(state.step))
            state, chunk_losses = chunk_fn(state, n)
            loss = float(np.mean(np.asarray(chunk_losses)))
            if not np.isfinite(loss):
                raise FloatingPointError(f"{desc}: non-finite loss at step {int(state.step)}")
            losses.append(loss)
            bar.update(n)
            bar.set_postfix(loss=f"{loss:.4g}")
            if log_file is not None:
                log_file.write(json.dumps({"step": int(state.step), "loss": loss,
                                           "time": time.perf_counter() - t0}) + "\n")
                log_file.flush()
            if mgr is not None:
                save_state(mgr, int(state.step), state)
    finally:
        bar.close()
        if log_file is not None:
            log_file.close()
        if mgr is not None:
            mgr.wait_until_finished()
            mgr.close()
    return state, {"loss_per_chunk": losses, "final_loss": losses[-1] if losses else None,
                   "resumed_from_step": resumed, "steps": int(state.step),
                   "seconds": time.perf_counter() - t0}
