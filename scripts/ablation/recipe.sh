#!/usr/bin/env bash
# The paper's ablation (Table II) on the twin's peg-insertion: four variants trained on the same
# demonstrations, with the same budget, seeds and sampler, then evaluated with the same protocol.
#   (a) metadp        MetaDP (meta vector + current end-effector token)
#   (b) no-meta       without the meta vector           (model.use_meta = false)
#   (c) no-ee         without the current EE token      (model.use_ee_token = false)
#   (d) neither       3D Diffuser Actor's equivalent    (both off)
# usage: scripts/ablation/recipe.sh WORK_DIR [STEPS [FINISH_STEPS]]
# The budget, the same for all four: STEPS = 6000 at lr 3e-4, then to 8000 at lr 1e-4 (about 75 minutes per
# variant on an idle 2-core CPU VM, plus about 20 minutes for its evaluation), from scratch on 300
# demonstrations. It is about half the shipped checkpoint's 18000 steps, so that a variant fits one session
# of that machine beside its other work; (a) is therefore not the shipped checkpoint.
# Every step resumes: demonstrations already stored are skipped, a run with checkpoints continues
# (--resume), an evaluation folder keeps its recorded episodes. Run it again after an interruption.
# The results land in WORK_DIR/<variant>/eval/eval_info.json; scripts/ablation/table.py turns them into the
# README's table and WORK_DIR/ablation.json. Copy each finished variant's metrics.csv and eval folder into
# results/<variant>/ (same layout; results/README.md) and run table.py on results/ for the committed JSON.
# VARIANTS="metadp no-meta" trains and evaluates only those (default: all four, in this order).
set -euo pipefail
WORK=${1:?usage: recipe.sh WORK_DIR [STEPS [FINISH_STEPS]]}
STEPS=${2:-6000}
FINISH_STEPS=${3:-2000}
HERE=$(cd "$(dirname "$0")" && pwd)
MDP=${MDP:-metadp-deploy}
DEVICE=${DEVICE:-cpu}
VARIANTS=${VARIANTS:-metadp no-meta no-ee neither}

# 1. The demonstrations: 100 centred grasps (seed 0) and 200 off-centre grasps (seed 1, up to 8 mm).
$MDP sim-demos --task peg-insertion --episodes 100 --seed 0 --out "$WORK/demos" --no-progress
$MDP sim-demos --task peg-insertion --episodes 200 --seed 1 --grasp-jitter 8 --out "$WORK/demos" --no-progress

# The [model] table of a variant. The EE token joins residually (policy README, "The EE token's fusion": with
# the plain MLP form and the meta vector, the rotation was not learnt in the first 1000 steps).
switches() {
    case "$1" in
        metadp) printf '[model]\nuse_meta = true\nuse_ee_token = true\nee_fusion = "residual"\n' ;;
        no-meta) printf '[model]\nuse_meta = false\nuse_ee_token = true\nee_fusion = "residual"\n' ;;
        no-ee) printf '[model]\nuse_meta = true\nuse_ee_token = false\n' ;;
        neither) printf '[model]\nuse_meta = false\nuse_ee_token = false\n' ;;
    esac
}

mkdir -p "$WORK/configs"
for variant in metadp no-meta no-ee neither; do
    for phase in 3e-4 1e-4; do
        { cat "$HERE/base.toml"; printf 'lr = %s\n\n' "$phase"; switches "$variant"; } \
            > "$WORK/configs/$variant-lr$phase.toml"
    done
done

for variant in $VARIANTS; do
    case "$variant" in
        metadp | no-meta | no-ee | neither) ;;
        *) echo "recipe.sh: unknown variant '$variant' in VARIANTS (metadp, no-meta, no-ee, neither)" >&2; exit 2 ;;
    esac
    run="$WORK/$variant/run"
    resume=()
    [ -e "$run/latest" ] && resume=(--resume)
    # 2. Train: STEPS at lr 3e-4, then the same run to STEPS + FINISH_STEPS at lr 1e-4.
    $MDP train --data "$WORK/demos" --out "$run" --config "$WORK/configs/$variant-lr3e-4.toml" \
        --train-steps "$STEPS" --device "$DEVICE" --no-progress "${resume[@]}"
    $MDP train --data "$WORK/demos" --out "$run" --config "$WORK/configs/$variant-lr1e-4.toml" \
        --train-steps "$((STEPS + FINISH_STEPS))" --device "$DEVICE" --no-progress --resume
    # 3. Evaluate: the README's protocol, 5 runs x 25 unseen seeds (from 1000), through the UR emulator.
    $MDP -q eval --robot sim-ur3 --backend emulator --episodes 25 --runs 5 --seed 1000 \
        --checkpoint "$run" --out "$WORK/$variant/eval" --videos none
done
python "$HERE/table.py" "$WORK"
