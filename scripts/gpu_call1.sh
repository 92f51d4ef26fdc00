#!/usr/bin/env bash
# GPU session call 1: sanity + ground truth, renderer and reachability benchmarks, privileged solvers.
set -o pipefail
R=/tmp/runs; mkdir -p $R
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
python -c "import jax, mujoco, brax, distrax, hj_reachability; from mujoco import mjx; print(jax.__version__, jax.devices(), mujoco.__version__)" 2>&1 | tail -2 | tee -a $OUT/gpu.txt
run() { local t=$1; shift; echo "=== $* (limit ${t}s)"; timeout $t "$@" 2>&1 | grep -v -E 'it/s|s/it' | tail -25; }
run 110 python -m benchmarks.bench_groundtruth --preset paper --out $R/gt
run 150 python -m benchmarks.bench_render --preset paper --out $R/render
run 120 python -m benchmarks.bench_reachability --preset paper --out $R/reach
run 100 python -m experiments.dubins_privileged_reachability --solver ddqn --preset paper --out $R/priv_ddqn --no-progress
run 170 python -m experiments.dubins_privileged_reachability --solver sac --preset paper --out $R/priv_sac --no-progress
for f in $R/gt/*.json $R/render/*.json $R/reach/*.json; do cp $f $OUT/ 2>/dev/null; done
cp $R/priv_ddqn/results.json $OUT/priv_ddqn_results.json 2>/dev/null; cp $R/priv_sac/results.json $OUT/priv_sac_results.json 2>/dev/null
ls -la $OUT
