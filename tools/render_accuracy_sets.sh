#!/usr/bin/env bash
# Renders of the accuracy work (docs/SYNTH.md): in order, a 60-frame test set of the training
# distribution, a 60-frame second test set unlike it (profile novel), then the 1500-frame
# training set. Every step resumes where a killed run stopped (same bytes), so re-running this
# script continues the renders; finished steps take seconds. Low priority: others keep the CPU.
#   usage: tools/render_accuracy_sets.sh [OUT]    (default OUT: /work/data/synth2; logs in OUT/../logs)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/work/data/synth2}
LOGS=$(dirname "$OUT")/logs
mkdir -p "$OUT" "$LOGS"
# nice alone does not yield to processes of other sessions where the kernel groups tasks per
# session (autogroup): lower this session's group too, where the kernel has one.
if [ -w /proc/self/autogroup ]; then echo 19 > /proc/self/autogroup; fi
run() {  # NAME ARGS...: one resumable generator call, logged
    local name=$1; shift
    echo "$(date -Is) start $name" >> "$LOGS/$name.log"
    nice -n 19 python -m export.synth --workers 2 --no-progress "$@" >> "$LOGS/$name.log" 2>&1
    echo "$(date -Is) done $name" >> "$LOGS/$name.log"
}
run accuracy_test  --out "$OUT/accuracy" --profile accuracy --split test  --scenes 15  --frames 4 --seed 0
run novel_test     --out "$OUT/novel"    --profile novel    --split test  --scenes 15  --frames 4 --seed 0
run accuracy_train --out "$OUT/accuracy" --profile accuracy --split train --scenes 375 --frames 4 --seed 0
