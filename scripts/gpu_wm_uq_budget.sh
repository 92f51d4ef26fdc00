#!/usr/bin/env bash
# One GPU call, two budgeted paper-size jobs side by side (GPU memory split): (A) Dubins obstacle
# dataset + world model (#3: held-out failure balanced accuracy, imagination error curve, steps/s);
# (B) Dubins OOD-only dataset + world model + ensemble (log JRD, pairwise C-S, total) with their
# OOD AUROC (#4). WM_STEPS / UQ_STEPS set the budget; T_WAIT s after the start the small outputs
# are packed to $OUT whether or not every stage finished.
# METHODS (default "jrd pairwise_cs total") and JOBS (default "obstacle ood") choose what runs.
# Usage: WM_STEPS=3000 UQ_STEPS=6000 T_WAIT=470 bash scripts/gpu_run.sh bash scripts/gpu_wm_uq_budget.sh
set -o pipefail
T0=$(date +%s); R=${RUNS:-/tmp/runs/budget}; mkdir -p $R; WM=${WM_STEPS:-3000}; UQ=${UQ_STEPS:-6000}
P=${PRESET:-paper}; G=${GRID:-51}; NE=${NE:-1000}; NC=${NC:-500}; IMG=${IMG:-128}  # smaller: a CPU dry run
METHODS=${METHODS:-jrd pairwise_cs total}; JOBS=${JOBS:-obstacle ood}
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9/$(echo $JOBS | wc -w), 2))")
m() { echo "+ $(date +%T) $*"; python -m "$@" --no-progress 2>&1 | grep -v -E 'it/s\]|s/it\]|cuda_timer'; }
mg() { echo "+ $(date +%T) $*"; python -m "$@" 2>&1; }
job_obstacle() {
  mg experiments.dubins_groundtruth --failure obstacle --grid $G --preset $P --out $R/gt_obstacle
  mg experiments.dubins_dataset --setting obstacle --gt $R/gt_obstacle/groundtruth.npz --num-expert $NE \
    --num-random 50 --num-calibration $NC --image-size $IMG --preset $P --seed 0 --out $R/data_obstacle
  m experiments.train_world_model --data $R/data_obstacle --preset $P --seed 0 --steps $WM --out $R/wm_obstacle
}
job_ood() {
  mg experiments.dubins_groundtruth --failure bands --grid $G --preset $P --out $R/gt_bands
  mg experiments.dubins_dataset --setting ood_only --gt $R/gt_bands/groundtruth.npz --num-expert $NE \
    --num-random 0 --num-calibration $NC --image-size $IMG --preset $P --seed 0 --num-ood-eval $NC --out $R/data_ood
  m experiments.train_world_model --data $R/data_ood --preset $P --seed 0 --steps $WM --out $R/wm_ood
  for meth in $METHODS; do
    lat=(); [ -f $R/uq_jrd/latents.npz ] && lat=(--latents $R/uq_jrd/latents.npz)
    m experiments.train_uncertainty --world-model $R/wm_ood --data $R/data_ood --method $meth --preset $P \
      --seed 0 --steps $UQ "${lat[@]}" --out $R/uq_$meth
  done
}
pa=; pb=
[[ " $JOBS " == *" obstacle "* ]] && { setsid bash -c "$(declare -f m mg job_obstacle); R=$R WM=$WM P=$P G=$G NE=$NE NC=$NC IMG=$IMG; job_obstacle" > $R/obstacle.log 2>&1 < /dev/null & pa=$!; }
[[ " $JOBS " == *" ood "* ]] && { setsid bash -c "$(declare -f m mg job_ood); R=$R WM=$WM UQ=$UQ METHODS=\"$METHODS\" P=$P G=$G NE=$NE NC=$NC IMG=$IMG; job_ood" > $R/ood.log 2>&1 < /dev/null & pb=$!; }
while [ $(( $(date +%s) - T0 )) -lt ${T_WAIT:-470} ] && { kill -0 ${pa:-2147483647} 2>/dev/null || kill -0 ${pb:-2147483647} 2>/dev/null; }; do sleep 5; done
for j in $JOBS; do echo "== $j"; tail -25 $R/$j.log; done
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $OUT/gpu.txt
cd $R && find . \( -name '*.json' -o -name '*.png' -o -name '*.jsonl' -o -name '*.log' \) -size -3M | tar czf $OUT/results.tgz -T -
ls -la $OUT
