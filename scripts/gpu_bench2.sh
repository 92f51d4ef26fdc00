#!/usr/bin/env bash
# GPU call (session 2): world-model training steps/s + 4096-latent imagination (f32, bf16), ensemble/JRD
# in JAX (tf32, bf16, padded, f32) and PyTorch on the same card, filter decision latency (f32, bf16),
# optionally (T_BLK > 0) the MJX block env at 1024 / 4096 envs with and without cameras.
# Each benchmark is time-boxed and writes its JSON incrementally; JSONs land in $OUT.
set -o pipefail
R=/tmp/runs; mkdir -p $R
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
run() { local t=$1; shift; echo "=== $* (limit ${t}s) $(date +%T)"; timeout $t "$@" 2>&1 | grep -v -E 'it/s|s/it' | tail -15; }
run ${T_WM:-210} python -m benchmarks.bench_world_model --preset paper --no-compare --dtypes float32,bfloat16 --out $R/wm
run ${T_ENS:-180} bash -c "python -m benchmarks.bench_ensemble_jrd_torch --preset paper --out $R/ens; python -m benchmarks.bench_ensemble_jrd --preset paper --modes ${ENS_MODES:-tf32 bf16 bf16_pad64 f32} --latency-reps 200 --out $R/ens"
run ${T_FIL:-100} python -m benchmarks.bench_reachability --preset paper --skip ddqn imagination latent_ddqn --filter-dtypes float32 bfloat16 --out $R/reach
[ "${T_BLK:-0}" -gt 0 ] && run $T_BLK python -m benchmarks.bench_blocks_env --preset paper --out $R/blocks
for d in wm ens reach blocks; do for f in $R/$d/*.json; do [ -f "$f" ] && cp "$f" "$OUT/${d}_$(basename $f)"; done; done
ls -la $OUT
