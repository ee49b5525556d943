#!/usr/bin/env bash
# Second stage of the shipped default checkpoint: the first stage (recipe.sh: 14000 steps on 100 centred
# demonstrations) continued with `train --init-from` on 300 demonstrations, 100 centred grasps (seed 0) and
# 200 off-centre ones (seed 1, up to 8 mm), so that the policy sees the peg held off-centre, at lr 1e-4 with
# EMA (finetune.toml). Every step resumes: stored demonstrations are skipped, a run with checkpoints
# continues (--resume), the evaluation folder keeps its recorded episodes.
#   usage: scripts/default_checkpoint/finetune.sh WORK_DIR [TOTAL_STEPS]   (default 20000: 6000 more steps)
# INIT_FROM (default: the packaged checkpoint) is the first stage; the result is packaged into WORK_DIR/package
# and evaluated with the README's protocol (5 runs x 25 unseen seeds from 1000, UR emulator); copy the
# package into python/metadp_deploy/assets/default_checkpoint only when it beats the shipped one.
# WORKERS=N generates the demonstrations in N processes; on a GPU, DEVICE=cuda and scale TOTAL_STEPS up.
set -euo pipefail
WORK=${1:?usage: finetune.sh WORK_DIR [TOTAL_STEPS]}
TOTAL_STEPS=${2:-20000}
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
MDP=${MDP:-metadp-deploy}
DEVICE=${DEVICE:-cpu}
WORKERS=${WORKERS:-1}
INIT_FROM=${INIT_FROM:-$REPO/python/metadp_deploy/assets/default_checkpoint}

# 1. The demonstrations (the ablation's set: scripts/ablation/recipe.sh).
$MDP sim-demos --task peg-insertion --episodes 100 --seed 0 --out "$WORK/demos" --no-progress \
    --workers "$WORKERS"
$MDP sim-demos --task peg-insertion --episodes 200 --seed 1 --grasp-jitter 8 --out "$WORK/demos" \
    --no-progress --workers "$WORKERS"
# 2. Continue the first stage's weights (its model config and workspace) to TOTAL_STEPS.
start=(--init-from "$INIT_FROM")
[ -e "$WORK/run/latest" ] && start=(--resume)
$MDP train --data "$WORK/demos" --out "$WORK/run" --config "$HERE/finetune.toml" \
    --train-steps "$TOTAL_STEPS" --device "$DEVICE" --no-progress "${start[@]}"
# 3. Package the latest checkpoint (weights, config, instruction cache; no optimizer state).
python "$HERE/package.py" "$WORK/run" "$WORK/package"
# 4. Measure with the README's protocol through the UR emulator.
$MDP -q eval --robot sim-ur3 --backend emulator --episodes 25 --runs 5 --seed 1000 \
    --checkpoint "$WORK/package" --out "$WORK/eval" --videos failures
