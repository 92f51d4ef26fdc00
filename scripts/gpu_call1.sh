#!/usr/bin/env bash
# GPU call 1: sanity + benchmarks of ground truth, ensemble/JRD (JAX and PyTorch), renderer, reachability.
set -o pipefail
R=/tmp/runs; mkdir -p $R
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
python -c "import jax, mujoco, brax, distrax, hj_reachability; from mujoco import mjx; print(jax.__version__, jax.devices(), mujoco.__version__)" 2>&1 | tail -2 | tee -a $OUT/gpu.txt
run() { local t=$1; shift; echo "=== $* (limit ${t}s)"; timeout $t "$@" 2>&1 | grep -v -E 'it/s|s/it' | tail -15; }
run 90 python -m benchmarks.bench_groundtruth --preset paper --out $R/gt
run 200 bash -c "python -m benchmarks.bench_ensemble_jrd --preset paper --out $R/ens && python -m benchmarks.bench_ensemble_jrd_torch --preset paper --out $R/ens"
run 120 python -m benchmarks.bench_render --preset paper --out $R/render
run 110 python -m benchmarks.bench_reachability --preset paper --out $R/reach
for d in gt ens render reach; do for f in $R/$d/*.json; do [ -f "$f" ] && cp "$f" "$OUT/${d}_$(basename $f)"; done; done
ls -la $OUT
