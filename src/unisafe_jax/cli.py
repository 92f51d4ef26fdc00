"""Shared command-line conventions for every launchable module.

Every module under ``experiments/`` and ``benchmarks/`` takes ``--preset {smoke,quick,paper}``
and ``--out DIR``. ``smoke`` runs in seconds (CI), ``quick`` in minutes on a laptop CPU,
``paper`` uses the paper's sizes and is meant for a GPU. ``--devices N`` (default: every visible
device) runs the module's ``main`` inside :func:`unisafe_jax.sharding.data_parallel` (decorate it
with :func:`with_devices`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
from pathlib import Path
from typing import Any, Mapping, TypeVar

PRESETS = ("smoke", "quick", "paper")

T = TypeVar("T")


def base_parser(description: str, default_preset: str = "quick") -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with the shared ``--preset``, ``--out`` and ``--seed`` options."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--preset", choices=PRESETS, default=default_preset,
                        help="smoke: seconds (CI); quick: minutes on a CPU; paper: the paper's sizes (GPU)")
    parser.add_argument("--out", type=Path, required=True, help="directory for everything this run writes")
    parser.add_argument("--seed", type=int, default=0, help="base random seed")
    parser.add_argument("--devices", type=int, default=None,
                        help="devices to split batches over (data parallel; default: all visible devices)")
    return parser


def with_devices(main=None, *, setup=None):
    """Decorator for a module's ``main(argv=None)``: run it inside
    ``unisafe_jax.sharding.data_parallel(--devices)`` (every visible device by default; one device
    runs the single-device programs unchanged). ``setup()`` runs first, before anything starts a JAX
    backend -- where process-level XLA settings must go (``@with_devices(setup=configure_mjx_cpu)``):
    ``data_parallel`` lists the devices, which starts JAX and freezes ``XLA_FLAGS`` / ``PJRT_NPROC``."""
    def decorate(main):
        @functools.wraps(main)
        def wrapped(argv=None):
            if setup is not None:
                setup()
            from unisafe_jax.sharding import data_parallel

            pre = argparse.ArgumentParser(add_help=False)
            pre.add_argument("--devices", type=int, default=None)
            known, _ = pre.parse_known_args(argv)
            with data_parallel(known.devices):
                return main(argv)

        return wrapped

    return decorate if main is None else decorate(main)


def add_recompute_arg(parser: argparse.ArgumentParser) -> None:
    """``--recompute-changed`` for tools that read an experiment's run directory (see
    :func:`stage_policy`): without it a cached stage of another configuration stops the tool."""
    parser.add_argument("--recompute-changed", action="store_true",
                        help="retrain (and so wipe) a finished stage of --out whose configuration differs from "
                             "this command's; default: stop with an error naming the difference and leave the "
                             "run's stages as they are")


def stage_policy(args) -> str:
    """The stage cache's ``on_mismatch`` for a run-reading tool: ``"recompute"`` with
    ``--recompute-changed``, else ``"error"`` (:func:`unisafe_jax.stages.run_stage`)."""
    return "recompute" if getattr(args, "recompute_changed", False) else "error"


def select_preset(presets: Mapping[str, T], name: str, what: str = "preset") -> T:
    """Look up ``name`` in ``presets`` with an error that lists the valid choices."""
    if name not in presets:
        raise ValueError(f"unknown {what} {name!r}; choose one of {sorted(presets)}")
    return presets[name]


def override(config: T, **changes: Any) -> T:
    """``dataclasses.replace`` that ignores ``None`` values (unset command-line options)."""
    changes = {k: v for k, v in changes.items() if v is not None}
    if not changes:
        return config
    fields = {f.name for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    unknown = sorted(set(changes) - fields)
    if unknown:
        raise ValueError(f"{type(config).__name__} has no field(s) {unknown}")
    return dataclasses.replace(config, **changes)  # type: ignore[type-var]


PROVENANCE = "provenance.json"
LOCK = ".lock"
# options that change how a run goes, not what it computes: a rerun may change them
OPERATIONAL = frozenset({"out", "devices", "progress", "no_progress", "dry_run", "time_budget", "time_budget_s",
                         "budget_s"})


class OutDirInUse(RuntimeError):
    """Another process is writing into the same ``--out``."""


class OutDirConflict(FileExistsError):
    """``--out`` holds the outputs of a run with another configuration."""


_HELD_LOCKS: dict[str, int] = {}


def _lock_out_dir(path: Path, producer: str) -> None:
    """Hold an exclusive ``flock`` on ``path/.lock`` until this process exits (re-entrant in one
    process). A second process gets :class:`OutDirInUse` naming the holder."""
    import fcntl
    import time

    key = str(path.resolve())
    if key in _HELD_LOCKS:
        return
    fd = os.open(path / LOCK, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 400, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise OutDirInUse(f"--out {path} is being written by another run ({holder}); two writers would mix their "
                          "outputs. Wait for it to finish or pick another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()}, {producer}, since {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
    _HELD_LOCKS[key] = fd


def _producer() -> str:
    """The launchable module that called (``experiments.dubins_dataset``), for the record."""
    import sys

    frame = sys._getframe(2)
    g = frame.f_globals
    spec = g.get("__spec__")
    name = spec.name if spec is not None and spec.name else g.get("__name__", "?")
    return Path(g.get("__file__", "?")).stem if name == "__main__" else name


def run_config(args) -> dict:
    """What a run's outputs depend on: its parsed options minus the operational ones (``OPERATIONAL``)."""
    from unisafe_jax.io import to_jsonable

    cfg = vars(args) if hasattr(args, "__dict__") and not isinstance(args, Mapping) else dict(args)
    return to_jsonable({k: v for k, v in sorted(cfg.items()) if k not in OPERATIONAL})


def claim_out_dir(path: Path, config: Mapping[str, Any], producer: str | None = None,
                  on_change: str = "refuse") -> Path:
    """Lock ``path`` for this process and record what writes into it (``provenance.json``: producer,
    configuration, its hash, versions, host, pid, time). A directory that holds another producer's or
    another configuration's outputs is refused (:class:`OutDirConflict`, naming what differs) with
    ``on_change="refuse"``; ``on_change="history"`` (pipelines whose stage cache recomputes what
    changed) accepts it and keeps the earlier records under ``history``."""
    import socket
    import time

    import unisafe_jax
    from unisafe_jax.io import read_json, write_json
    from unisafe_jax.stages import config_hash

    if on_change not in ("refuse", "history"):
        raise ValueError(f"on_change must be 'refuse' or 'history', got {on_change!r}")
    producer = producer or _producer()
    _lock_out_dir(path, producer)
    config = run_config(config)
    h = config_hash({"producer": producer, "config": config})
    prov_path = path / PROVENANCE
    history = []
    if prov_path.exists():
        try:
            old = read_json(prov_path)
        except ValueError:
            old = {}
        if old.get("hash") != h:
            if on_change == "refuse":
                if old.get("producer") != producer:
                    what = f"{old.get('producer')!r}, not {producer!r}"
                else:
                    oc = old.get("config", {})
                    diff = [f"{k}: {oc.get(k)!r} -> {config.get(k)!r}" for k in sorted(set(oc) | set(config))
                            if oc.get(k) != config.get(k)]
                    what = "another configuration (" + "; ".join(diff[:6]) + ")"
                raise OutDirConflict(f"--out {path} holds the outputs of a run of {what}; its files would mix with "
                                     f"this run's (stale splits, results). Use a new --out, or delete {path} first")
            history = old.get("history", []) + [{k: old.get(k) for k in ("producer", "hash", "config", "started")}]
        else:
            history = old.get("history", [])
    write_json(prov_path, {"producer": producer, "hash": h, "config": config,
                           "unisafe_jax_version": unisafe_jax.__version__, "host": socket.gethostname(),
                           "pid": os.getpid(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "history": history})
    return path


def ensure_out_dir(path: Path, args=None, on_change: str = "refuse") -> Path:
    """Create ``path`` (and parents) and check that files can be written in it; fail clearly, before
    any work, if it exists as a file or cannot be written (a read-only file system, no permission).

    With ``args`` (the parsed options, or a configuration dict) the directory is also claimed
    (:func:`claim_out_dir`): locked against a second concurrent writer, its ``provenance.json``
    records what produced it, and a rerun with another configuration is refused (``on_change``)."""
    import tempfile

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"--out {path} exists and is not a directory")
    try:
        os.makedirs(path, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise PermissionError(f"--out {path}: cannot write there ({e.strerror or e})") from None
    if args is not None:
        claim_out_dir(path, args, _producer(), on_change)
    return path
