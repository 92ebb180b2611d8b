#!/usr/bin/env bash
# The trainings behind the bundled checkpoints and the figures in docs/training.md and docs/comms.md.
# Sequential (each run uses both cores through 2 rollout workers), resumable: rerunning the script
# resumes an interrupted run from its last finished iteration and skips finished ones; rerunning it
# with a larger TIMESTEPS extends every run from where it stopped (the same run, continued).
#   scripts/train_queue.sh [TIMESTEPS [DROPOUT_TIMESTEPS]]   logs in runs/train/<name>/train.log
# TIMESTEPS (default 300000) is the budget of issue 4's attention/MLP runs, DROPOUT_TIMESTEPS
# (default 300000) that of issue 6's edge-dropout runs, so one set can be extended alone.
set -u
cd "$(dirname "$0")/.."
ISSUE4_STEPS=${1:-300000}
ISSUE6_STEPS=${2:-300000}
AVFLEET=.venv/bin/avfleet
# The PPO update works on small tensors: OpenMP threads only spin-wait for each other (5x slower
# on this 2-core machine when anything else runs).
export OMP_NUM_THREADS=1

train() {  # steps, name, then avfleet train options
  local STEPS=$1 name=$2; shift 2
  local out=runs/train/$name
  local reached=0
  [[ -f $out/progress.csv ]] && reached=$(tail -n 1 "$out/progress.csv" | cut -d, -f2)
  if [[ -f $out/policy/policy.json && $reached =~ ^[0-9]+$ && $reached -ge $STEPS ]]; then
    echo "done: $name ($reached steps)"; return
  fi
  mkdir -p "$out"
  local resume=()
  [[ -f $out/trainer_state.pt ]] && resume=(--resume)
  echo "$(date +%T) train: $name"
  "$AVFLEET" train --timesteps "$STEPS" --out "$out" --no-progress "${resume[@]}" "$@" >> "$out/train.log" 2>&1 \
    || echo "$(date +%T) FAILED: $name (see $out/train.log)"
}

# Issue 4: attention vs MLP, merge2 and merge0, 3 seeds, the same budget for every run.
for seed in 0 1 2; do
  train "$ISSUE4_STEPS" "merge2_attention_s$seed" --scenario merge2 --arch attention --seed "$seed"
  train "$ISSUE4_STEPS" "merge0_attention_s$seed" --scenario merge0 --arch attention --seed "$seed"
  train "$ISSUE4_STEPS" "merge2_mlp_s$seed" --scenario merge2 --arch mlp --seed "$seed"
  train "$ISSUE4_STEPS" "merge0_mlp_s$seed" --scenario merge0 --arch mlp --seed "$seed"
done
# Issue 6 (paper figure 1c): merge2, max_rel_pos 1, trained with edge dropout.
for seed in 0 1 2; do
  for p in 0 0.2 0.5 0.8; do
    train "$ISSUE6_STEPS" "merge2_k1_drop${p}_s$seed" --scenario merge2 --arch attention --max-rel-pos 1 --edge-dropout "$p" --seed "$seed"
  done
done
echo "$(date +%T) queue finished"
