#!/usr/bin/env bash
# Recipe of the default checkpoint shipped in metadp_deploy/assets/default_checkpoint, in two stages.
# Runs the project's own commands: twin demonstrations → training → packaging → evaluation.
#   usage: scripts/default_checkpoint/recipe.sh WORK_DIR [STEPS [FINISH_STEPS [TOTAL_STEPS]]]
# Stage 1: 100 centred demonstrations, STEPS steps at lr 3e-4 (train.toml), then the same run to
# STEPS + FINISH_STEPS at lr 1e-4 (train_finish.toml), packaged into WORK_DIR/stage1. Stage 2 (finetune.sh):
# those weights continued to TOTAL_STEPS on 300 demonstrations, 200 of them off-centre grasps, at lr 1e-4 with
# EMA, packaged into WORK_DIR/finetune/package, evaluated (5 x 25 through the UR emulator) and installed as
# the default checkpoint. The shipped one used 11000 + 3000 steps (about 100 minutes of an idle 2-core CPU VM),
# then 4000 more (about 30 minutes); see the runtime README. On a GPU pass DEVICE=cuda and scale all three up.
set -euo pipefail
WORK=${1:?usage: recipe.sh WORK_DIR [STEPS [FINISH_STEPS [TOTAL_STEPS]]]}
STEPS=${2:-11000}
FINISH_STEPS=${3:-3000}
TOTAL_STEPS=${4:-$((STEPS + FINISH_STEPS + 4000))}
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
MDP=${MDP:-metadp-deploy}
DEVICE=${DEVICE:-cpu}

# 1. 100 successful expert demonstrations of peg-insertion on the twin UR3 (paper rig, seeds 0..).
$MDP sim-demos --task peg-insertion --episodes 100 --seed 0 --out "$WORK/demos" --no-progress
# 2. Stage 1: train with the policy's CPU configuration, then finish at a lower learning rate (the same run
#    resumed), and package the latest checkpoint (weights, config, instruction cache; no optimizer state).
$MDP train --data "$WORK/demos" --out "$WORK/run" --config "$HERE/train.toml" --train-steps "$STEPS" \
    --device "$DEVICE" --auto-workspace --no-progress
$MDP train --data "$WORK/demos" --out "$WORK/run" --config "$HERE/train_finish.toml" \
    --train-steps "$((STEPS + FINISH_STEPS))" --device "$DEVICE" --auto-workspace --no-progress --resume
python "$HERE/package.py" "$WORK/run" "$WORK/stage1"
# 3. Stage 2: the fine-tune on centred and off-centre grasps, packaged and evaluated (finetune.sh).
INIT_FROM="$WORK/stage1" DEVICE="$DEVICE" MDP="$MDP" "$HERE/finetune.sh" "$WORK/finetune" "$TOTAL_STEPS"
# 4. Install it, and measure the expert on the README's seeds as the reference.
python "$HERE/package.py" "$WORK/finetune/run" "$REPO/python/metadp_deploy/assets/default_checkpoint"
$MDP -q eval --robot sim-ur3 --episodes 25 --runs 1 --policy expert --json | tail -n 1 > "$WORK/eval_expert.json"
