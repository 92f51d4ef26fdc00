#!/usr/bin/env bash
# The project's test command (README): CPU-only, sized for a 2-core machine.
set -euo pipefail
cd "$(dirname "$0")/.."
export JAX_PLATFORMS=cpu
# MuJoCo MJX on the CPU with current jaxlib: without this one step can take seconds.
export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_use_fusion_emitters=false"
# Everything but MuJoCo MJX.
python -m pytest --ignore=tests/blocks --ignore=tests/blocks_render "$@"
# MJX on jax >= 0.10 CPU: with two XLA CPU threads a batched Cholesky in the constraint solver can
# deadlock (both pool threads wait on work queued behind themselves); one thread is robust.
PJRT_NPROC=1 python -m pytest tests/blocks tests/blocks_render "$@"
