#!/usr/bin/env bash
# GPU call: sanity + one benchmark per stage (ground truth, ensemble/JRD in JAX and PyTorch,
# reachability + filter, world model, MJX block env). Each is time-boxed; JSONs land in $OUT.
set -o pipefail
R=/tmp/runs; mkdir -p $R
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
python -c "import jax, mujoco, brax, distrax, hj_reachability; print(jax.__version__, jax.devices(), mujoco.__version__)" 2>&1 | tail -1 | tee -a $OUT/gpu.txt
run() { local t=$1; shift; echo "=== $* (limit ${t}s)"; timeout $t "$@" 2>&1 | grep -v -E 'it/s|s/it' | tail -12; }
run 60 python -m benchmarks.bench_groundtruth --preset paper --out $R/gt
run 120 bash -c "python -m benchmarks.bench_ensemble_jrd --preset paper --out $R/ens && python -m benchmarks.bench_ensemble_jrd_torch --preset paper --out $R/ens"
run 80 python -m benchmarks.bench_reachability --preset paper --out $R/reach
run 80 python -m benchmarks.bench_world_model --preset paper --out $R/wm
run 90 python -m benchmarks.bench_blocks_env --preset paper --out $R/blocks
for d in gt ens reach wm blocks; do for f in $R/$d/*.json; do [ -f "$f" ] && cp "$f" "$OUT/${d}_$(basename $f)"; done; done
ls -la $OUT
