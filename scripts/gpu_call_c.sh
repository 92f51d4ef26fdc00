#!/usr/bin/env bash
# GPU call: JAX ensemble/JRD modes (bf16, padded bf16, tf32) and the MJX block env with cameras
# (1024) and at 4096 envs (bare, env, env_cams). Time-boxed; JSONs land in $OUT.
set -o pipefail
R=/tmp/runs; mkdir -p $R
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/gpu.txt
run() { local t=$1; shift; echo "=== $* (limit ${t}s) $(date +%T)"; timeout $t "$@" 2>&1 | grep -v -E 'it/s|s/it|warp' | tail -25; }
run ${T_ENS:-150} python -m benchmarks.bench_ensemble_jrd --preset paper --modes bf16 bf16_pad64 tf32 --batches 1 4096 16384 65536 --latency-reps 200 --out $R/ens
run ${T_B1:-80} python -m benchmarks.bench_blocks_env --preset paper --batches 1024 --only env_cams --out $R/b1024
run ${T_B4:-170} python -m benchmarks.bench_blocks_env --preset paper --batches 4096 --out $R/b4096
for d in ens b1024 b4096; do for f in $R/$d/*.json; do [ -f "$f" ] && cp "$f" "$OUT/${d}_$(basename $f)"; done; done
ls -la $OUT
