#!/usr/bin/env bash
# Recipe of the Panda checkpoint shipped in metadp_deploy/assets/panda_checkpoint (square-peg, twin Panda,
# front + wrist cameras of the RLBench-like rig). The project's own commands: twin demonstrations → training →
# packaging → evaluation. Every step resumes (stored demonstrations are skipped, the run continues from its
# checkpoints, the evaluation folder keeps its recorded episodes): run it again after an interruption.
#   usage: scripts/panda_checkpoint/recipe.sh WORK_DIR [STEPS [FINISH_STEPS]]
# Training runs to STEPS at lr 3e-4 (train.toml), then, when FINISH_STEPS > 0, continues the same run to
# STEPS + FINISH_STEPS at lr 1e-4 (train_finish.toml).
#
# Two 256x256 cameras make a step about half as fast as the UR3's one-camera step: 0.6-1.3 steps/s on a
# 2-core CPU VM, so one 3-hour session trains about 4000-5000 steps. The checkpoint is therefore trained as a
# chain of runs, each one session long, each starting from the weights the one before packaged (INIT_FROM; the
# step count goes on, so STEPS is the chain's total). Until the chain reaches the goal (>= 80 % over 5 x 25), a
# stage packages into scripts/panda_checkpoint/stage/ (PACKAGE_TO) and sim-panda keeps its smoke-run default:
#   stage 1 (December 25, residual EE fusion), from scratch at lr 3e-4 (STAGES.md: where each stage stopped):
#     PACKAGE_TO=scripts/panda_checkpoint/stage EVAL_RUNS=0 recipe.sh WORK 5000 0
#   next: INIT_FROM=scripts/panda_checkpoint/stage PACKAGE_TO=... recipe.sh WORK2 STEPS FINISH_STEPS
# EVAL_RUNS=N sets the evaluation's runs of 25 episodes (default 5, the README's protocol; 0: none).
# On a GPU: DEVICE=cuda and scale the step counts up. WORKERS=N generates the demonstrations in N processes.
set -euo pipefail
WORK=${1:?usage: recipe.sh WORK_DIR [STEPS [FINISH_STEPS]]}
STEPS=${2:-5000}
FINISH_STEPS=${3:-0}
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
MDP=${MDP:-metadp-deploy}
DEVICE=${DEVICE:-cpu}
WORKERS=${WORKERS:-1}
EVAL_RUNS=${EVAL_RUNS:-5}
INIT_FROM=${INIT_FROM:-}
PACKAGE_TO=${PACKAGE_TO:-python/metadp_deploy/assets/panda_checkpoint}  # relative to the repository
case $INIT_FROM in /* | "") ;; *) INIT_FROM="$REPO/$INIT_FROM" ;; esac  # relative to the repository

# 1. 100 centred and 200 off-centre (up to 6 mm) expert grasps of square-peg (all variations, seeds 0 and 1).
$MDP sim-demos --task square-peg --episodes 100 --seed 0 --out "$WORK/demos" --no-progress \
    --workers "$WORKERS"
$MDP sim-demos --task square-peg --episodes 200 --seed 1 --grasp-jitter 6 --out "$WORK/demos" --no-progress \
    --workers "$WORKERS"
# 2. Train at lr 3e-4 (from INIT_FROM's weights when given), then the same run to STEPS + FINISH_STEPS at 1e-4.
start=()
if [ -e "$WORK/run/latest" ]; then
    start=(--resume)
elif [ -n "$INIT_FROM" ]; then
    start=(--init-from "$INIT_FROM")
fi
$MDP train --data "$WORK/demos" --out "$WORK/run" --config "$HERE/train.toml" --train-steps "$STEPS" \
    --device "$DEVICE" --no-progress "${start[@]}"
if [ "$FINISH_STEPS" -gt 0 ]; then
    $MDP train --data "$WORK/demos" --out "$WORK/run" --config "$HERE/train_finish.toml" \
        --train-steps "$((STEPS + FINISH_STEPS))" --device "$DEVICE" --no-progress --resume
fi
# 3. Package the latest checkpoint (weights, config, instruction cache; no optimizer state).
python "$REPO/scripts/default_checkpoint/package.py" "$WORK/run" "$REPO/$PACKAGE_TO"
# 4. Measure with the README's protocol: EVAL_RUNS runs x 25 unseen seeds (from 1000), and the expert on the
#    same seeds.
[ "$EVAL_RUNS" -gt 0 ] || exit 0
$MDP -q eval --robot sim-panda --episodes 25 --runs "$EVAL_RUNS" --seed 1000 --checkpoint "$WORK/run" \
    --out "$WORK/eval" --videos failures
cp "$WORK/eval/eval_info.json" "$HERE/eval_policy.json"
$MDP -q eval --robot sim-panda --episodes 25 --runs "$EVAL_RUNS" --seed 1000 --policy expert \
    --out "$WORK/eval_expert" --videos none
cp "$WORK/eval_expert/eval_info.json" "$HERE/eval_expert.json"
