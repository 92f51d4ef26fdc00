"""Atomic file writes, one-rename directory replacement, JSON helpers and a record of the device a run used."""

from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if hasattr(obj, "__array__"):
        arr = np.asarray(obj)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None if np.isnan(obj) else (1e309 if obj > 0 else -1e309)
    return obj


def to_jsonable(obj: Any) -> Any:
    """Convert dataclasses, numpy/jax arrays and paths into plain JSON types."""
    return _jsonable(obj)


def remove_stale_temporaries(directory: str | os.PathLike, name: str) -> None:
    """Delete the temporary files (``.<name>.*.tmp*``) that writes of ``name`` killed before their
    rename left in ``directory``. (One writer per file: a concurrent writer's temporary would go too,
    and its rename would then fail loudly rather than corrupt anything.)"""
    import glob

    for stale in Path(directory).glob(f".{glob.escape(name)}.*.tmp*"):
        if stale.name.count(".") != name.count(".") + 3 + stale.name.endswith((".npy", ".npz")):
            continue   # another file's temporary (".obs.image.X.tmp.npy" is not one of "obs")
        try:
            stale.unlink()
        except FileNotFoundError:
            pass


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _default_mode(fd_or_path) -> None:
    """Give a ``mkstemp`` file (mode 0600) the mode a plain ``open`` would: 0666 minus the umask, so a
    shared dataset or filter is readable by whoever the user's umask lets read it."""
    mode = 0o666 & ~_umask()
    if isinstance(fd_or_path, int):
        os.fchmod(fd_or_path, mode)
    else:
        os.chmod(fd_or_path, mode)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same directory, then rename.

    A reader never sees a half-written file: either the old content or the new one. Temporaries of
    earlier writes killed mid-way are removed first; a failed write (a full disk) removes its own.
    The file gets the mode ``open`` would give it (0666 minus the umask), not ``mkstemp``'s 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        _default_mode(fd)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Atomically write ``obj`` as indented JSON."""
    text = json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n"
    return atomic_write_bytes(path, text.encode())


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e}); the file may be truncated") from None


def atomic_save_npz(path: str | os.PathLike, **arrays: Any) -> Path:
    """``np.savez`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.npz", dir=path.parent)
    os.close(fd)
    try:
        _default_mode(tmp)
        np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def read_npz(path: str | os.PathLike) -> dict[str, Any]:
    """Every array of an ``.npz`` (as ``jnp`` arrays; never unpickled), with errors that name the file
    when it is missing, truncated or not an npz."""
    import zipfile

    import jax.numpy as jnp

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: jnp.asarray(f[k]) for k in f.files}
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable .npz ({type(e).__name__}: {e}); the file is truncated or "
                         "corrupted") from None


def cpu_model() -> str:
    """The host CPU's model name (Linux ``/proc/cpuinfo``; elsewhere ``platform.processor()``; "unknown")."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip() or "unknown"
    except OSError:
        pass
    return platform.processor() or "unknown"


def device_info() -> dict[str, Any]:
    """What ran this: JAX backend, device kind and count, versions, host, the CPU model and the XLA flags.

    A seed reproduces bit for bit on one machine; on another CPU model (or another jaxlib, or other XLA
    flags) XLA may order floating-point work differently and the trained models differ: these keys say
    which figures may be compared exactly. ``xla_flags`` is ``XLA_FLAGS`` as set when this is called
    (the launchers set it before JAX starts; XLA reads it once, at backend start)."""
    import jax
    import jaxlib

    devices = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind if devices else "none",
        "device_count": len(devices),
        "jax_version": jax.__version__,
        "jaxlib_version": getattr(jaxlib, "__version__", "unknown"),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu_model(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def device_line(info: dict) -> str:
    """One line for a results.md: ``cpu (cpu x 1; AMD EPYC; jax 0.10.2)`` from :func:`device_info`'s dict
    (keys it lacks -- results written before they were recorded -- are left out)."""
    head = f"{info.get('backend', '?')} ({info.get('device_kind', '?')} x {info.get('device_count', '?')}"
    extra = [x for x in (info.get("cpu_model"), f"jax {info['jax_version']}" if "jax_version" in info else None) if x]
    return head + "".join(f"; {x}" for x in extra) + ")"


# --- one-rename directory replacement -------------------------------------------------------------

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two directories atomically (Linux ``renameat2``); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):     # EINVAL / ENOSYS / EOPNOTSUPP: file system or kernel without it
        return False
    raise OSError(err, f"renameat2({a}, {b}, RENAME_EXCHANGE): {os.strerror(err)}")


def replace_directory(new: Path, target: Path) -> None:
    """Put directory ``new`` at ``target`` in one rename, then delete what was there."""
    new, target = Path(new), Path(target)
    if not target.exists():
        os.rename(new, target)
        return
    if _exchange(new, target):                 # target now holds the new tree, ``new`` the old one
        shutil.rmtree(new, ignore_errors=True)
        return
    old = target.with_name(f".{target.name}.old-{os.getpid()}")
    os.rename(target, old)                     # fallback: two renames (a moment with no target)
    os.rename(new, target)
    shutil.rmtree(old, ignore_errors=True)
