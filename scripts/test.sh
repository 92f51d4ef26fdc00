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
# One persistent XLA compilation cache for this invocation's processes (workers, the trainers the
# killed-run tests spawn, the MJX and multi-device parts): many tests build the same smoke-size
# stages anew, and a second compile of the same program is then read from disk. Fresh each run, so
# nothing carries over between runs; removed at exit.
JAX_COMPILATION_CACHE_DIR="$(mktemp -d)"
export JAX_COMPILATION_CACHE_DIR JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0.5
trap 'rm -rf "$JAX_COMPILATION_CACHE_DIR"' EXIT
# 1. Everything but MuJoCo MJX and the multi-device tests.
python -m pytest "${XDIST[@]}" --ignore=tests/blocks --ignore=tests/blocks_render --ignore=tests/sharding "$@"
# 2. Data parallelism on 4 host "devices" (the flag must be set before JAX starts, hence a process),
# in the background while 3 runs: 3's MJX processes are single-threaded (below) and one of its two
# workers idles for minutes behind the block-experiment file, so 2 fills that core. Its report
# follows 3's; either failing fails the script.
P2_LOG="$(mktemp)"
XLA_FLAGS="$XLA_FLAGS --xla_force_host_platform_device_count=4" python -m pytest tests/sharding "$@" >"$P2_LOG" 2>&1 &
P2=$!
# 3. MJX on jax >= 0.10 CPU: with two XLA CPU threads a batched Cholesky in the constraint solver can
# deadlock (both pool threads wait on work queued behind themselves); one thread per process is robust.
status=0
PJRT_NPROC=1 python -m pytest "${XDIST[@]}" tests/blocks tests/blocks_render "$@" || status=$?
p2=0
wait "$P2" || p2=$?
echo "=== tests/sharding (ran alongside the MJX tests) ==="
cat "$P2_LOG"
rm -f "$P2_LOG"
if [ "$p2" -eq 134 ]; then
  # Seen once (2026-12-24, 2-core AMD EPYC): the 4-virtual-device XLA CPU process aborted (SIGABRT, no Python
  # error) inside a jitted gather while the MJX tests ran beside it; alone it passed. Rerun it once, alone, and
  # say so: an abort that repeats without the contention fails the script.
  echo "=== tests/sharding aborted (SIGABRT) beside the MJX tests: rerunning it alone ==="
  p2=0
  XLA_FLAGS="$XLA_FLAGS --xla_force_host_platform_device_count=4" python -m pytest tests/sharding "$@" || p2=$?
fi
[ "$p2" -eq 0 ] || status=$p2
exit "$status"
