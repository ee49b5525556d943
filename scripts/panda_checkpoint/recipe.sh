#!/usr/bin/env bash
# Recipe of the Panda checkpoint shipped in metadp_deploy/assets/panda_checkpoint (square-peg, twin Panda,
# front + wrist cameras of the RLBench-like rig). The project's own commands: twin demonstrations → training →
# packaging → evaluation. Every step resumes (stored demonstrations are skipped, the run continues from its
# checkpoints, the evaluation folder keeps its recorded episodes): run it again after an interruption.
#   usage: scripts/panda_checkpoint/recipe.sh WORK_DIR [STEPS [FINISH_STEPS]]
# On a GPU: DEVICE=cuda and scale both step counts up.
set -euo pipefail
WORK=${1:?usage: recipe.sh WORK_DIR [STEPS [FINISH_STEPS]]}
STEPS=${2:-12000}
FINISH_STEPS=${3:-4000}
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
MDP=${MDP:-metadp-deploy}
DEVICE=${DEVICE:-cpu}

# 1. 100 centred and 200 off-centre (up to 6 mm) expert grasps of square-peg (all variations, seeds 0 and 1).
$MDP sim-demos --task square-peg --episodes 100 --seed 0 --out "$WORK/demos" --no-progress
$MDP sim-demos --task square-peg --episodes 200 --seed 1 --grasp-jitter 6 --out "$WORK/demos" --no-progress
# 2. Train at lr 3e-4, then the same run to STEPS + FINISH_STEPS at lr 1e-4.
resume=()
[ -e "$WORK/run/latest" ] && resume=(--resume)
$MDP train --data "$WORK/demos" --out "$WORK/run" --config "$HERE/train.toml" --train-steps "$STEPS" \
    --device "$DEVICE" --no-progress "${resume[@]}"
$MDP train --data "$WORK/demos" --out "$WORK/run" --config "$HERE/train_finish.toml" \
    --train-steps "$((STEPS + FINISH_STEPS))" --device "$DEVICE" --no-progress --resume
# 3. Package the latest checkpoint (weights, config, instruction cache; no optimizer state).
python "$REPO/scripts/default_checkpoint/package.py" "$WORK/run" "$REPO/python/metadp_deploy/assets/panda_checkpoint"
# 4. Measure with the README's protocol: 5 runs x 25 unseen seeds (from 1000), and the expert on the same seeds.
$MDP -q eval --robot sim-panda --episodes 25 --runs 5 --seed 1000 --checkpoint "$WORK/run" \
    --out "$WORK/eval" --videos failures
cp "$WORK/eval/eval_info.json" "$HERE/eval_policy.json"
$MDP -q eval --robot sim-panda --episodes 25 --runs 5 --seed 1000 --policy expert --out "$WORK/eval_expert" \
    --videos none
cp "$WORK/eval_expert/eval_info.json" "$HERE/eval_expert.json"
