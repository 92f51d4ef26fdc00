#!/usr/bin/env bash
# GPU call: one Dubins experiment at the paper's data and model sizes with a training budget
# (EXP, WM_STEPS, UQ_STEPS, REACH_UPDATES, SEEDS, T_EXP), then optionally (T_PPO > 0) the PPO
# wall-clock of the block task. Small outputs (results, stage JSONs, plots, logs) come back as one
# tarball in $OUT; the run directory itself stays on the machine.
set -o pipefail
R=/tmp/runs/${EXP:-dubins_obstacle}; mkdir -p $R
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
args=(--preset paper --out $R --seeds ${SEEDS:-1})
[ -n "$WM_STEPS" ] && args+=(--wm-steps $WM_STEPS)
[ -n "$UQ_STEPS" ] && args+=(--uq-steps $UQ_STEPS)
[ -n "$REACH_UPDATES" ] && args+=(--reach-updates $REACH_UPDATES)
echo "=== experiments.${EXP:-dubins_obstacle} ${args[*]} $(date +%T)"
timeout ${T_EXP:-480} python -m experiments.${EXP:-dubins_obstacle} "${args[@]}" 2>&1 | grep -v -E 'it/s\]|s/it\]' | tee $OUT/exp.log | tail -40
if [ "${T_PPO:-0}" -gt 0 ]; then
  echo "=== PPO wall-clock $(date +%T)"
  timeout $T_PPO python -m benchmarks.bench_blocks_env --preset paper --ppo --skip-env --out /tmp/runs/ppo 2>&1 | tail -8
  cp /tmp/runs/ppo/*.json $OUT/ 2>/dev/null
fi
cd /tmp/runs && find . \( -name '*.json' -o -name '*.md' -o -name '*.png' -o -name '*.jsonl' -o -name '*.log' \) -size -3M \
  | tar czf $OUT/results.tgz -T - && ls -la $OUT
