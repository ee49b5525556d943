#!/usr/bin/env bash
# The shipped checkpoint with the consensus of K samples per keypose (run/eval --samples K), on the seeds of
# eval_recovery.sh (1000..1024, unseen in the demonstrations), direct lock-step backend, DDIM 10 steps; with
# and without the approach rules, and once with the recovery rules. Each run leaves eval_info.json (and the
# failure report) in its --out folder; the eval_info.json files are committed in eval_samples/.
# Then the defaults (16 samples, approach rules on) through the UR emulator with the README's protocol.
# Usage: bash scripts/default_checkpoint/eval_samples.sh [WORK]   (default WORK: ./eval_samples)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
WORK=${1:-eval_samples}
MDP=${MDP:-metadp-deploy}
mkdir -p "$HERE/eval_samples"
run() {  # name, then the extra options
    local name=$1
    shift
    $MDP eval --robot sim-ur3 --backend direct --episodes 25 --runs 1 --seed 1000 --videos none \
        --out "$WORK/$name" "$@"
    cp "$WORK/$name/eval_info.json" "$HERE/eval_samples/$name.json"
}
for k in 1 3 5 9 16 32; do
    run "direct_s$k" --samples "$k" --no-approach
done
for k in 5 9 16; do
    run "direct_s${k}_approach" --samples "$k" --approach
done
run direct_s5_recovery --samples 5 --no-approach --recovery
run direct_s5_both --samples 5 --recovery --approach
# The defaults through the UR emulator: 5 runs x 25 unseen seeds.
$MDP eval --robot sim-ur3 --backend emulator --episodes 25 --runs 5 --seed 1000 --videos failures \
    --out "$WORK/emulator_default"
cp "$WORK/emulator_default/eval_info.json" "$HERE/eval_samples/emulator_default.json"
# ... the defaults on seeds no choice was made on (5000 + r*100000 + i).
$MDP eval --robot sim-ur3 --backend emulator --episodes 25 --runs 5 --seed 5000 --videos none \
    --out "$WORK/emulator_default_seed5000"
cp "$WORK/emulator_default_seed5000/eval_info.json" "$HERE/eval_samples/emulator_default_seed5000.json"
# ... and with 32 samples.
$MDP eval --robot sim-ur3 --backend emulator --episodes 25 --runs 5 --seed 1000 --videos failures \
    --samples 32 --out "$WORK/emulator_s32"
cp "$WORK/emulator_s32/eval_info.json" "$HERE/eval_samples/emulator_s32.json"
