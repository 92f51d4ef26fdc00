#!/usr/bin/env bash
# GPU calls: run Dubins experiments (EXPS, default dubins_obstacle; ARGS_<exp> extra arguments) at
# paper sizes in the background (setsid, so they outlive the call while the machine is held), their
# world-model steps sized to WM_BUDGET_S seconds at RATE steps/s (default: the train-step rate a
# bench_world_model_parts run left in /tmp/runs/wmp, else 13). Several experiments share the GPU
# (memory split evenly). Waits up to T_WAIT s, then packs the small outputs to $OUT. If all have
# finished and EXTRA=1, the camera env and the PPO wall-clock run in what is left.
set -o pipefail
T0=$(date +%s); EXPS=${EXPS:-dubins_obstacle}; n=$(echo $EXPS | wc -w)
rate=${RATE:-$(python3 -c "import json;print(json.load(open('/tmp/runs/wmp/bench_world_model_parts.json'))['parts']['train_step_unroll1']['steps_per_second'])" 2>/dev/null || echo 13)}
pids=()
for EXP in $EXPS; do
  R=/tmp/runs/$EXP; mkdir -p $R
  if [ ! -f $R/launched ]; then
    steps=$(python3 -c "print(max(1000, int($rate*${WM_BUDGET_S:-450}/$n)//500*500))")
    extra_var="ARGS_$EXP"; extra="${!extra_var}"
    echo "$EXP: train-step rate $rate/s shared by $n -> --wm-steps $steps $extra"; echo $steps > $R/launched
    XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9/$n, 2))") setsid nohup bash scripts/gpu_run.sh \
      python -m experiments.$EXP --preset ${PRESET:-paper} --out $R --wm-steps $steps --uq-steps ${UQ_STEPS:-15000} \
      $extra > $R/exp.log 2>&1 < /dev/null &
    echo $! > $R/pid
  fi
  pids+=($(cat $R/pid))
done
alive() { for p in "${pids[@]}"; do kill -0 $p 2>/dev/null && return 0; done; return 1; }
end=$(( T0 + ${T_WAIT:-560} ))
while [ $(date +%s) -lt $end ] && alive; do sleep 5; done
for EXP in $EXPS; do
  kill -0 $(cat /tmp/runs/$EXP/pid) 2>/dev/null && echo "== $EXP STILL RUNNING $(date +%T)" || echo "== $EXP FINISHED $(date +%T)"
  grep -v -E 'it/s\]|s/it\]' /tmp/runs/$EXP/exp.log | tail -$(( 30 / n ))
done
if [ "${EXTRA:-0}" = 1 ] && ! alive; then
  left=$(( end - $(date +%s) ))
  if [ $left -gt 60 ]; then
    echo "=== ppo ($left s left)"; timeout $(( left - 5 )) bash scripts/gpu_run.sh python -m benchmarks.bench_blocks_env \
      --preset paper --ppo --skip-env --out /tmp/runs/ppo 2>&1 | grep --line-buffered -v -E 'it/s|warp' | tail -12
  fi
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $OUT/gpu.txt
cd /tmp/runs && find $EXPS ppo \( -name '*.json' -o -name '*.md' -o -name '*.png' -o -name '*.jsonl' -o -name '*.log' \) -size -3M 2>/dev/null \
  | tar czf $OUT/results.tgz -T - ; ls -la $OUT
