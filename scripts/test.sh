#!/usr/bin/env bash
# The project's test command (README): CPU-only, sized for a 2-core machine, three pytest processes.
set -euo pipefail
cd "$(dirname "$0")/.."
export JAX_PLATFORMS=cpu
# MuJoCo MJX on the CPU with current jaxlib: without this one step can take seconds.
export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_use_fusion_emitters=false"
# Two pytest workers (pytest-xdist), whole files per worker: XLA compiles on one thread, so two
# processes keep both cores busy through the compile-bound tests.
XDIST=(-n 2 --dist loadfile)
# 1. Everything but MuJoCo MJX and the multi-device tests.
python -m pytest "${XDIST[@]}" --ignore=tests/blocks --ignore=tests/blocks_render --ignore=tests/sharding "$@"
# 2. Data parallelism on 4 host "devices" (the flag must be set before JAX starts, hence a process).
XLA_FLAGS="$XLA_FLAGS --xla_force_host_platform_device_count=4" python -m pytest "${XDIST[@]}" tests/sharding "$@"
# 3. MJX on jax >= 0.10 CPU: with two XLA CPU threads a batched Cholesky in the constraint solver can
# deadlock (both pool threads wait on work queued behind themselves); one thread per process is robust.
PJRT_NPROC=1 python -m pytest "${XDIST[@]}" tests/blocks tests/blocks_render "$@"
