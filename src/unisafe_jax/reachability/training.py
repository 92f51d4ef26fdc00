"""DDQN / SAC training on the shared host loop (:func:`unisafe_jax.training.run_loop`).

The solver supplies ``init() -> state`` and ``chunk(state, n) -> (state, metrics)`` where ``state``
is a pytree with an integer ``updates`` field and ``chunk`` runs ``n`` updates inside one jitted
``lax.scan``. With a ``workdir`` the state is checkpointed there (orbax, every
``ckpt_interval_s`` seconds and at the end) and a later call with the same directory resumes from
the newest checkpoint; metrics go to ``workdir/metrics.jsonl``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from unisafe_jax.sharding import num_shards, replicate, shard_batch


def run_training(init: Callable[[], Any], chunk: Callable[[Any, int], tuple[Any, dict]], total_updates: int,
                 chunk_size: int, workdir: Path | None = None, progress: bool = True, desc: str = "train",
                 ckpt_interval_s: float = 120.0, progress_fn=None) -> tuple[Any, list[dict], float]:
    """Run ``total_updates`` updates in chunks -> (state, per-chunk metrics, wall seconds of the loop,
    first-chunk compilation included). Non-finite metrics raise ``FloatingPointError``. Each metrics
    row also carries ``updates`` and ``resumed_from``."""
    from unisafe_jax.training import run_loop

    state = init()
    if num_shards() > 1:  # sharding.data_parallel: networks and replay on every device, rollouts split
        state = replicate(state).replace(env_state=shard_batch(state.env_state))
    state, loop = run_loop(state, chunk, total_updates, chunk_size, workdir=workdir, progress=progress, desc=desc,
                           progress_fn=progress_fn, checkpoint_every_s=ckpt_interval_s,
                           postfix=("loss", "critic_loss", "q_mean", "alpha"))
    history = [dict(r, updates=r["step"], resumed_from=loop.resumed_from) for r in loop.history
               if r["step"] > loop.resumed_from]
    return state, history, loop.seconds


__all__ = ["run_training"]
