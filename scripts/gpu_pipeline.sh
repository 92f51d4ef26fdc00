#!/usr/bin/env bash
# GPU calls: run one Dubins experiment at paper sizes in the background (setsid, so it
# outlives the call while the machine is held), its world-model steps sized to WM_BUDGET_S seconds
# at RATE steps/s (default: the train-step rate call 1 measured, else 13); wait up to T_WAIT s, then pack the small outputs to $OUT.
# If it has finished and EXTRA=1, the camera env and the PPO wall-clock run in what is left.
set -o pipefail
T0=$(date +%s); EXP=${EXP:-dubins_obstacle}; R=/tmp/runs/$EXP; mkdir -p $R
if [ ! -f $R/launched ]; then
  rate=${RATE:-$(python3 -c "import json;print(json.load(open('/tmp/runs/wmp/bench_world_model_parts.json'))['parts']['train_step_unroll1']['steps_per_second'])" 2>/dev/null || echo 13)}
  steps=$(python3 -c "print(max(1000, int($rate*${WM_BUDGET_S:-450})//500*500))")
  echo "train-step rate $rate/s -> --wm-steps $steps"; echo $steps > $R/launched
  setsid nohup bash scripts/gpu_run.sh python -m experiments.$EXP --preset ${PRESET:-paper} --out $R --wm-steps $steps \
    --uq-steps ${UQ_STEPS:-15000} > $R/exp.log 2>&1 < /dev/null &
  echo $! > $R/pid
fi
end=$(( T0 + ${T_WAIT:-560} ))
while [ $(date +%s) -lt $end ] && kill -0 $(cat $R/pid) 2>/dev/null; do sleep 5; done
kill -0 $(cat $R/pid) 2>/dev/null && echo "STILL RUNNING $(date +%T)" || echo "FINISHED $(date +%T)"
grep -v -E 'it/s\]|s/it\]' $R/exp.log | tail -30
if [ "${EXTRA:-0}" = 1 ] && ! kill -0 $(cat $R/pid) 2>/dev/null; then
  left=$(( end - $(date +%s) ))
  if [ $left -gt 60 ]; then
    echo "=== cams ($left s left)"; timeout $(( left * 6 / 10 )) bash scripts/gpu_run.sh python -m benchmarks.bench_blocks_env \
      --preset paper --batches 1024 --only env_cams --geom-loop unroll --out /tmp/runs/cams 2>&1 | grep -v -E 'it/s|warp' | tail -8
    left=$(( end - $(date +%s) ))
    echo "=== ppo ($left s left)"; timeout $(( left > 5 ? left - 5 : 1 )) bash scripts/gpu_run.sh python -m benchmarks.bench_blocks_env \
      --preset paper --ppo --skip-env --out /tmp/runs/ppo 2>&1 | tail -6
  fi
fi
cd /tmp/runs && find $EXP cams ppo \( -name '*.json' -o -name '*.md' -o -name '*.png' -o -name '*.jsonl' -o -name '*.log' \) -size -3M 2>/dev/null \
  | tar czf $OUT/results.tgz -T - ; ls -la $OUT
