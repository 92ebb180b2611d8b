#!/usr/bin/env bash
# The trainings behind the bundled checkpoints and the figures in docs/training.md and docs/comms.md.
# Sequential (each run uses both cores through 2 rollout workers), resumable: rerunning the script
# resumes an interrupted run from its last finished iteration and skips finished ones; rerunning it
# with a larger STEPS extends every run of the set from where it stopped (the same run, continued).
#   [THREADS=1] [SEEDS="0 1 2"] scripts/train_queue.sh SET [STEPS]      logs in <run folder>/train.log
# SET is one of
#   demand   the product's defaults, reward `demand`: attention and MLP on merge2 and merge0, seeds 0-2,
#            in runs/train_demand/ (STEPS default 3000000); seed by seed, so pairs finish together
#   finetune the product's defaults by warm start, reward `demand`: each architecture's flow-reward merge2
#            run s7 (checkpoints/flow/merge2_2700k/, which already serves the demand) fine-tuned on merge2
#            and on merge0 (merge0's MLP from checkpoints/flow/merge0_3600k/merge0_mlp_s0), seeds 0-2, in
#            runs/train_finetune/ (STEPS default 1000000)
#   mix      cross-context: the merge2 default (checkpoints/merge2_attention) fine-tuned with reward `demand`
#            on merge0+merge1+merge2 (each episode one of them), seeds 0-2, in runs/train_finetune/mix_attention_s<seed>
#            (STEPS default 1000000)
#   merge0best  merge0's default by a longer warm start, reward `demand`: the flow-reward merge0 attention runs
#            that already serve merge0's demand best (checkpoints/flow/merge0_3600k/merge0_attention_s<seed>;
#            s2 and s5: 1.04-1.05x IDM's outflow, 1.17-1.18x its system speed on seeds 1000-1004) fine-tuned on
#            merge0, in runs/train_finetune/merge0best_attention_s<seed> (SEEDS default "2 5", STEPS default 1000000)
#   poisson  the merge2 default fine-tuned with reward `demand` on merge2 with Poisson inflows
#            (`--set inflow_process=poisson`: exponential gaps, drawn per episode, instead of Flow's fixed
#            periods), seeds SEEDS, in runs/train_finetune/merge2_poisson_attention_s<seed> (STEPS default 1000000)
#   poisson_scratch  attention from scratch with reward `demand` on merge2 with Poisson inflows, seeds SEEDS,
#            in runs/train_demand/merge2_poisson_attention_s<seed> (STEPS default 3300000, the committed run)
#   flow     the paper's attention/MLP pairs with Flow's reward, in runs/train/ (STEPS default 300000;
#            MERGE0_STEPS=N gives the merge0 pair a budget of its own)
# (The paper's figure 1c, edge dropout, is a study: avfleet study studies/fig1c.toml.)
set -u
cd "$(dirname "$0")/.."
SET=${1:?usage: scripts/train_queue.sh demand|finetune|mix|merge0best|poisson|poisson_scratch|flow [STEPS]}
AVFLEET=.venv/bin/avfleet
# Torch threads for the policy's half of the PPO update. Its value half runs at the same time in
# rollout worker 0, so on a 2-core machine 1 keeps both cores busy and 2 is slower (docs/training.md);
# more only on a machine with more cores.
THREADS=${THREADS:-1}
# merge0best starts from the two flow-reward runs that serve merge0 best; every other set from seeds 0-2
[[ $SET == merge0best ]] && DEFAULT_SEEDS="2 5" || DEFAULT_SEEDS="0 1 2"
SEEDS=${SEEDS:-$DEFAULT_SEEDS}
export OMP_NUM_THREADS=$THREADS

train() {  # steps, run folder, then avfleet train options
  local STEPS=$1 out=$2; shift 2
  local name=$out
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

case $SET in
  demand)
    for seed in $SEEDS; do
      for scenario in merge2 merge0; do
        for arch in attention mlp; do
          train "${2:-3000000}" "runs/train_demand/${scenario}_${arch}_s$seed" --scenario "$scenario" --arch "$arch" \
            --seed "$seed" --reward demand
        done
      done
    done ;;
  finetune)
    for seed in $SEEDS; do
      for scenario in merge2 merge0; do
        for arch in attention mlp; do
          parent=checkpoints/flow/merge2_2700k/merge2_${arch}_s7/policy
          # the MLP's input size is fixed by its scenario's AV count: merge0's starts from merge0's flow run
          [[ $arch == mlp && $scenario == merge0 ]] && parent=checkpoints/flow/merge0_3600k/merge0_mlp_s0/policy
          train "${2:-1000000}" "runs/train_finetune/${scenario}_${arch}_s$seed" --scenario "$scenario" --arch "$arch" \
            --seed "$seed" --reward demand --init-from "$parent"
        done
      done
    done ;;
  mix)
    for seed in $SEEDS; do
      train "${2:-1000000}" "runs/train_finetune/mix_attention_s$seed" --scenario merge0+merge1+merge2 --arch attention \
        --seed "$seed" --reward demand --init-from checkpoints/merge2_attention
    done ;;
  merge0best)
    for seed in $SEEDS; do
      train "${2:-1000000}" "runs/train_finetune/merge0best_attention_s$seed" --scenario merge0 --arch attention \
        --seed "$seed" --reward demand --init-from "checkpoints/flow/merge0_3600k/merge0_attention_s$seed/policy"
    done ;;
  poisson)
    for seed in $SEEDS; do
      train "${2:-1000000}" "runs/train_finetune/merge2_poisson_attention_s$seed" --scenario merge2 --arch attention \
        --seed "$seed" --reward demand --set inflow_process=poisson --init-from checkpoints/merge2_attention
    done ;;
  poisson_scratch)
    for seed in $SEEDS; do
      train "${2:-3300000}" "runs/train_demand/merge2_poisson_attention_s$seed" --scenario merge2 \
        --arch attention --seed "$seed" --reward demand --set inflow_process=poisson
    done ;;
  flow)
    declare -A PAIR_STEPS=([merge2]=${2:-300000} [merge0]=${MERGE0_STEPS:-${2:-300000}})
    for scenario in merge2 merge0; do
      for seed in $SEEDS; do
        for arch in attention mlp; do
          train "${PAIR_STEPS[$scenario]}" "runs/train/${scenario}_${arch}_s$seed" --scenario "$scenario" --arch "$arch" \
            --seed "$seed" --reward flow
        done
      done
    done ;;
  *) echo "unknown SET $SET: demand, finetune, mix or flow" >&2; exit 2 ;;
esac
echo "$(date +%T) queue finished"
