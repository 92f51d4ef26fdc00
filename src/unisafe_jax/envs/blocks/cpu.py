"""Safe XLA CPU settings for MJX, applied by the block-task launchers before JAX starts.

With jaxlib >= 0.10 on the CPU, MJX's batched Cholesky deadlocked with two XLA CPU threads (both
pool threads waited on work queued behind themselves; 6 of 6 runs of the tower scene on a 2-core
machine); one thread (``PJRT_NPROC=1``) ran every time. Without
``--xla_cpu_use_fusion_emitters=false`` one batched step can take seconds. Both are environment
settings that jaxlib reads when its CPU client starts, so :func:`configure_mjx_cpu` must run before
the first JAX computation; a value the user set is kept. The fusion flag is known to the jaxlib
releases it was measured on (0.10.x) and *fatal* where it is not (jaxlib 0.11.2 with CUDA aborts
with "Unknown flag in XLA_FLAGS", 2026-12-24, H200), so it is added only below jaxlib 0.11
(:data:`FUSION_FLAG_BEFORE`).
"""

from __future__ import annotations

import os
from typing import Callable

FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
FUSION_FLAG_BEFORE = (0, 11)     # jaxlib versions below this know the flag


def _jaxlib_version() -> tuple[int, ...]:
    import jaxlib.version

    parts = []
    for p in jaxlib.version.__version__.split(".")[:3]:
        digits = "".join(c for c in p if c.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def configure_mjx_cpu(log: Callable[[str], None] = print) -> dict:
    """Set ``PJRT_NPROC=1`` (unless set) and add the fusion flag to ``XLA_FLAGS`` (unless present, or
    jaxlib is too new to know it: then the log line says it was left out).

    Returns the settings in effect. Harmless on a GPU machine (they only shape the CPU client). Once
    a JAX backend has started the settings cannot take effect in this process: then nothing is changed
    and a warning says so (MJX on the CPU would run one batched step in seconds, not milliseconds).
    """
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        flags = os.environ.get("XLA_FLAGS", "")
        needs_flag = _jaxlib_version() < FUSION_FLAG_BEFORE
        in_effect = "PJRT_NPROC" in os.environ and (not needs_flag or "xla_cpu_use_fusion_emitters" in flags)
        if not in_effect:
            import warnings

            warnings.warn("configure_mjx_cpu: JAX has already started a backend, so PJRT_NPROC=1 and "
                          f"{FUSION_FLAG} cannot take effect in this process; call it before the first JAX "
                          "call (launchers: @with_devices(setup=configure_mjx_cpu)) or set both in the "
                          "environment", RuntimeWarning, stacklevel=2)
        return {"PJRT_NPROC": os.environ.get("PJRT_NPROC"), "XLA_FLAGS": flags, "applied": in_effect}
    changed = []
    if "PJRT_NPROC" not in os.environ:
        os.environ["PJRT_NPROC"] = "1"
        changed.append("PJRT_NPROC=1")
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        if _jaxlib_version() < FUSION_FLAG_BEFORE:
            os.environ["XLA_FLAGS"] = f"{flags} {FUSION_FLAG}".strip()
            changed.append(FUSION_FLAG)
        else:
            changed.append(f"(not {FUSION_FLAG}: jaxlib {'.'.join(map(str, _jaxlib_version()))} does not know it)")
    os.environ.setdefault("XLA_FLAGS", "")
    if changed:
        log(f"[mjx cpu] {' '.join(changed)} (MJX on the CPU; see unisafe_jax.envs.blocks.cpu)")
    return {"PJRT_NPROC": os.environ["PJRT_NPROC"], "XLA_FLAGS": os.environ["XLA_FLAGS"], "applied": True}


__all__ = ["configure_mjx_cpu", "FUSION_FLAG", "FUSION_FLAG_BEFORE"]
