#!/usr/bin/env bash
# The project's test command (README): CPU-only, sized for a 2-core machine.
set -euo pipefail
cd "$(dirname "$0")/.."
export JAX_PLATFORMS=cpu
# MuJoCo MJX on the CPU with current jaxlib: without this one step can take seconds.
export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_use_fusion_emitters=false"
exec python -m pytest "$@"
