"""Thin host loop shared by the solvers: jitted chunks, tqdm progress, JSONL log, orbax checkpoints.

The solver supplies ``init() -> state`` and ``chunk(state, n) -> (state, metrics)`` where ``state``
is a pytree with an integer ``updates`` field and ``chunk`` runs ``n`` updates inside one jitted
``lax.scan``. With ``ckpt_dir`` the state is saved (orbax) every ``ckpt_interval_s`` seconds and at
the end, and a later call with the same directory resumes from the newest checkpoint instead of
starting over (the JSONL log then repeats the chunks after that checkpoint).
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


def _save(mngr, step: int, state: Any) -> None:
    save_state(mngr, step, state)


def _restore(mngr, like: Any) -> tuple[Any, int] | None:
    step = mngr.latest_step()
    if step is None:
        return None
    return restore_state(mngr, like, step), int(step)


def save_checkpoint(ckpt_dir: Path, step: int, state: Any) -> None:
    """Save ``state`` as step ``step`` in ``ckpt_dir`` (orbax, keeps the newest two)."""
    with _manager(ckpt_dir) as mngr:
        _save(mngr, step, state)


def restore_checkpoint(ckpt_dir: Path, like: Any) -> tuple[Any, int] | None:
    """Newest checkpoint in ``ckpt_dir`` restored into the structure of ``like`` (or None)."""
    if not Path(ckpt_dir).exists():
        return None
    with _manager(ckpt_dir) as mngr:
        return _restore(mngr, like)


def run_training(init: Callable[[], Any], chunk: Callable[[Any, int], tuple[Any, dict]], total_updates: int,
                 chunk_size: int, ckpt_dir: Path | None = None, log_path: Path | None = None,
                 progress: bool = True, desc: str = "train",
                 ckpt_interval_s: float = 120.0) -> tuple[Any, list[dict], float]:
    """Run ``total_updates`` updates in chunks -> (state, per-chunk metrics, wall seconds of the loop,
    first-chunk compilation included). Non-finite metrics raise ``FloatingPointError``.

    Checkpoints are written after a chunk when ``ckpt_interval_s`` seconds have passed since the
    last one, and always after the final chunk (replay buffers of latents can be GBs)."""
    from tqdm.auto import tqdm

    state = init()
    mngr = _manager(ckpt_dir) if ckpt_dir is not None else None
    if mngr is not None:
        restored = _restore(mngr, state)
        if restored is not None:
            state, _ = restored
    done = start = int(state.updates)
    history: list[dict] = []
    bar = tqdm(total=total_updates, initial=done, desc=desc, disable=not progress, dynamic_ncols=True)
    t0 = last_save = time.perf_counter()
    while done < total_updates:
        n = min(chunk_size, total_updates - done)
        state, metrics = chunk(state, n)
        metrics = {k: float(np.asarray(v)) for k, v in jax.device_get(metrics).items()}
        done = int(state.updates)
        metrics["updates"] = done
        metrics["resumed_from"] = start
        metrics["elapsed_s"] = time.perf_counter() - t0
        history.append(metrics)
        if not all(np.isfinite(v) for v in metrics.values()):
            bar.close()
            if mngr is not None:
                mngr.close()
            raise FloatingPointError(f"{desc}: non-finite training metrics at update {done}: {metrics}")
        if log_path is not None:
            with open(log_path, "a") as f:
                f.write(json.dumps(metrics) + "\n")
        if mngr is not None and (done >= total_updates or time.perf_counter() - last_save >= ckpt_interval_s):
            _save(mngr, done, state)
            last_save = time.perf_counter()
        bar.update(n)
        bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items() if k in ("loss", "critic_loss", "q_mean", "alpha")})
    bar.close()
    if mngr is not None:
        mngr.close()
    return state, history, time.perf_counter() - t0


__all__ = ["run_training", "save_checkpoint", "restore_checkpoint"]
