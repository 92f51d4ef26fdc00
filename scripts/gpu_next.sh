#!/usr/bin/env bash
# GPU call prepared for the next session (each part time-boxed, JSONs to $OUT):
#  1. where a paper-size world-model step spends its time (and whether unrolling the scan helps),
#  2. the filter with the padded-bf16 ensemble,
#  3. the renderer's compile time / throughput alone, and the camera env with another ray loop.
set -o pipefail
R=/tmp/runs; mkdir -p $R
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/gpu.txt
run() { local t=$1; shift; echo "=== $* (limit ${t}s) $(date +%T)"; timeout $t "$@" 2>&1 | grep -v -E 'it/s|s/it|warp' | tail -20; }
run ${T_WMP:-200} python -m benchmarks.bench_world_model_parts --preset paper --out $R/wmp
run ${T_FIL:-90} python -m benchmarks.bench_reachability --preset paper --skip ddqn imagination latent_ddqn --filter-dtypes bfloat16_pad64 --out $R/reach
# batch-1 latency is launch-bound (~35 kernels for the encoder + posterior): try XLA's CUDA graphs for every size
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_graph_min_graph_size=1" run ${T_FIL2:-80} python -m benchmarks.bench_reachability --preset paper --skip ddqn imagination latent_ddqn --filter-dtypes bfloat16_pad64 --out $R/reach_graphs
run ${T_REN:-120} python -m benchmarks.bench_render --preset paper --out $R/render
run ${T_CAM:-150} python -m benchmarks.bench_blocks_env --preset paper --batches 1024 --only env_cams --geom-loop unroll --out $R/cams
for d in wmp reach reach_graphs render cams; do for f in $R/$d/*.json; do [ -f "$f" ] && cp "$f" "$OUT/${d}_$(basename $f)"; done; done
ls -la $OUT
