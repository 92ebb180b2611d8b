#!/usr/bin/env bash
# The trainings behind the bundled checkpoints and the figures in docs/training.md and docs/comms.md.
# Sequential (each run uses both cores through 2 rollout workers), resumable: rerunning the script
# resumes an interrupted run from its last finished iteration and skips finished ones; rerunning it
# with a larger TIMESTEPS extends every run from where it stopped (the same run, continued).
#   [THREADS=1] scripts/train_queue.sh [TIMESTEPS [DROPOUT_TIMESTEPS]]   logs in runs/train/<name>/train.log
# TIMESTEPS (default 300000) is the budget of issue 4's attention/MLP runs, DROPOUT_TIMESTEPS
# (default 300000) that of issue 6's edge-dropout runs, so one set can be extended alone;
# MERGE0_STEPS=N gives issue 4's merge0 pair a budget of its own (each pair shares one budget).
set -u
cd "$(dirname "$0")/.."
ISSUE4_STEPS=${1:-300000}
ISSUE6_STEPS=${2:-300000}
declare -A PAIR_STEPS=([merge2]=$ISSUE4_STEPS [merge0]=${MERGE0_STEPS:-$ISSUE4_STEPS})
AVFLEET=.venv/bin/avfleet
# Torch threads for the policy's half of the PPO update. Its value half runs at the same time in
# rollout worker 0, so on a 2-core machine 1 keeps both cores busy and 2 is slower (docs/training.md);
# more only on a machine with more cores.
THREADS=${THREADS:-1}
export OMP_NUM_THREADS=$THREADS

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
  "$AVFLEET" train --timesteps "$STEPS" --out "$out" --threads "$THREADS" --no-progress "${resume[@]}" "$@" >> "$out/train.log" 2>&1 \
    || echo "$(date +%T) FAILED: $name (see $out/train.log)"
}

# Issue 4: attention vs MLP, merge2 and merge0, 3 seeds, the same budget for every run
# (merge2's six first: the default policy comes from there).
for scenario in merge2 merge0; do
  for seed in 0 1 2; do
    for arch in attention mlp; do
      train "${PAIR_STEPS[$scenario]}" "${scenario}_${arch}_s$seed" --scenario "$scenario" --arch "$arch" --seed "$seed"
    done
  done
done
# Issue 6 (paper figure 1c): merge2, max_rel_pos 1, trained with edge dropout.
for seed in 0 1 2; do
  for p in 0 0.2 0.5 0.8; do
    train "$ISSUE6_STEPS" "merge2_k1_drop${p}_s$seed" --scenario merge2 --arch attention --max-rel-pos 1 --edge-dropout "$p" --seed "$seed"
  done
done
echo "$(date +%T) queue finished"
