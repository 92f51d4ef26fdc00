"""Ensemble and flow training on the shared host loop (:func:`unisafe_jax.training.run_loop`).

``chunk_fn(state, num_steps) -> (state, losses)`` must be a jitted function of a pytree state
holding an integer ``step`` field; a checkpoint is written after every chunk.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable


def run_chunks(state: Any, chunk_fn: Callable, total_steps: int, chunk_steps: int,
               out_dir: str | Path | None = None, progress: bool = True, desc: str = "train",
               ) -> tuple[Any, dict[str, Any]]:
    """Run ``chunk_fn`` until ``state.step == total_steps``; resume from ``out_dir/checkpoints``.

    Returns the final state and metrics: ``loss_per_chunk`` (mean loss of every chunk run in
    this call), ``final_loss``, ``resumed_from_step``, ``steps``, ``seconds``.
    """
    from unisafe_jax.training import run_loop

    state, loop = run_loop(state, chunk_fn, total_steps, chunk_steps, workdir=out_dir, progress=progress, desc=desc,
                           checkpoint_every_s=None, checkpoint_every_steps=1)
    losses = [r["loss"] for r in loop.history if r["step"] > loop.resumed_from]
    return state, {"loss_per_chunk": losses, "final_loss": losses[-1] if losses else None,
                   "resumed_from_step": loop.resumed_from, "steps": loop.steps, "seconds": loop.seconds}
