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


def ensure_out_dir(path: Path) -> Path:
    """Create ``path`` (and parents) and check that files can be written in it; fail clearly, before
    any work, if it exists as a file or cannot be written (a read-only file system, no permission)."""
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
    return path
