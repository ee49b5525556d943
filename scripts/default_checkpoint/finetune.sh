#!/usr/bin/env bash
# Stage 2 of the shipped default checkpoint (recipe.sh runs both stages): the first stage's weights (14000
# steps on 100 centred demonstrations) continued with `train --init-from` on 300 demonstrations, 100 centred
# grasps (seed 0) and 200 off-centre ones (seed 1, up to 8 mm), at lr 1e-4 with EMA (finetune.toml). The
# off-centre episodes' approach and grasp stages are left out of training (their targets are the perturbed
# grasp; DatasetConfig.perturbed): the policy learns to grasp from the centred demonstrations and to correct
# an off-centre grasp at the pre-release from the others. Every step resumes: stored demonstrations are
# skipped, a run with checkpoints continues (--resume), the evaluation folder keeps its recorded episodes.
#   usage: INIT_FROM=STAGE1 scripts/default_checkpoint/finetune.sh WORK_DIR [TOTAL_STEPS]   (default 18000)
# INIT_FROM: the first stage's package (recipe.sh writes WORK/stage1; the shipped first stage is the default
# checkpoint of git history before December 24: `git log -- python/metadp_deploy/assets/default_checkpoint`).
# The result is packaged into WORK_DIR/package and evaluated with the README's protocol (5 runs x 25 unseen
# seeds from 1000, UR emulator, the defaults: 16 samples, DDIM 10 steps, approach rules on); its record goes to
# scripts/default_checkpoint/eval_finetune/emulator_default.json.
# WORKERS=N generates the demonstrations in N processes; on a GPU, DEVICE=cuda and scale TOTAL_STEPS up.
set -euo pipefail
WORK=${1:?usage: finetune.sh WORK_DIR [TOTAL_STEPS]}
TOTAL_STEPS=${2:-18000}
HERE=$(cd "$(dirname "$0")" && pwd)
MDP=${MDP:-metadp-deploy}
DEVICE=${DEVICE:-cpu}
WORKERS=${WORKERS:-1}
INIT_FROM=${INIT_FROM:?set INIT_FROM to the first stage (recipe.sh packages it into WORK/stage1)}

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
mkdir -p "$HERE/eval_finetune"
cp "$WORK/eval/eval_info.json" "$HERE/eval_finetune/emulator_default.json"
