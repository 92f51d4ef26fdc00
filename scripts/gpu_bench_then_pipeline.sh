#!/usr/bin/env bash
# GPU call (each part time-boxed, JSONs to $OUT): the world-model step after the
# sub-pixel decoder fix, the filter with the padded-bf16 ensemble (+ CUDA graphs); then the paper-size
# Dubins obstacle pipeline starts in the background (scripts/gpu_pipeline.sh) and is waited on
# (PIPE=0: the camera env and the PPO wall-clock instead).
set -o pipefail
T0=$(date +%s); R=/tmp/runs; mkdir -p $R
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/gpu.txt
run() { local t=$1; shift; echo "=== $* (limit ${t}s) $(date +%T)"; timeout $t "$@" 2>&1 | grep -v -E 'it/s|s/it|warp' | tail -14; }
run ${T_WMP:-170} python -m benchmarks.bench_world_model_parts --preset paper --unrolls 1 8 --out $R/wmp
run ${T_FIL:-70} python -m benchmarks.bench_reachability --preset paper --skip ddqn imagination latent_ddqn --filter-dtypes bfloat16_pad64 --out $R/reach
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_graph_min_graph_size=1" run ${T_FIL2:-60} python -m benchmarks.bench_reachability --preset paper --skip ddqn imagination latent_ddqn --filter-dtypes bfloat16_pad64 --out $R/reach_graphs
for d in wmp reach reach_graphs; do for f in $R/$d/*.json; do [ -f "$f" ] && cp "$f" "$OUT/${d}_$(basename $f)"; done; done
if [ "${PIPE:-1}" = 1 ]; then
  T_WAIT=$(( ${CALL_S:-570} - ($(date +%s) - T0) )) bash scripts/gpu_pipeline.sh
else  # no time for the pipeline: the camera env and the PPO wall-clock instead
  run ${T_CAM:-150} python -m benchmarks.bench_blocks_env --preset paper --batches 1024 --only env_cams --geom-loop unroll --out $R/cams
  run ${T_PPO:-120} python -m benchmarks.bench_blocks_env --preset paper --ppo --skip-env --out $R/ppo
  for d in cams ppo; do for f in $R/$d/*.json; do [ -f "$f" ] && cp "$f" "$OUT/${d}_$(basename $f)"; done; done
fi
