#!/usr/bin/env bash
# The shipped checkpoint with and without phase-aware recovery and approach rules, on the same seeds
# (1000..1024, unseen in the demonstrations), direct lock-step backend, the checkpoint's sampler (DDIM, 10
# steps). Each run leaves its eval_info.json, failure report (report.md, report.json, pictures) and failure
# GIFs in its --out folder; the eval_info.json files are committed next to this script.
# Usage: bash scripts/default_checkpoint/eval_recovery.sh [WORK]   (default WORK: ./eval_recovery)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
WORK=${1:-eval_recovery}
MDP=${MDP:-metadp-deploy}
run() {  # name, then the extra options
    local name=$1
    shift
    $MDP eval --robot sim-ur3 --backend direct --episodes 25 --runs 1 --seed 1000 --out "$WORK/$name" "$@"
    cp "$WORK/$name/eval_info.json" "$HERE/eval_$name.json"
}
# One sample per keypose, as these were measured before the consensus of samples (eval_samples.sh).
run recovery_off --samples 1 --no-approach
run recovery_on --samples 1 --no-approach --recovery
run approach_on --samples 1 --approach
run recovery_approach_on --samples 1 --recovery --approach
