#!/usr/bin/env bash
# Stage-2 variants on run 4's data and stage 1 (docs/RESULTS.md, Tables 1 and 2): a data root
# that holds the first 74 training scenes of the accuracy set (symbolic links: the set run 4 was
# trained on) and its test split, a run folder whose stage 1 is the shipped one (models/, read
# back from its graph), then `stage2` and `export` of each variant given. Every step resumes where
# a killed run stopped; run two invocations side by side to use two cores.
#   usage: tools/embedding_runs.sh RUN EMBEDDING:FEATURES:INPUTS...
#   e.g.   tools/embedding_runs.sh /work/data/r16 gcn:no_normals:estimated pointformer:no_normals:ground_truth
#   then   python -m export.train report --run-dir RUN --embedding pointformer --features full --stage2-inputs estimated
# Needs the accuracy renders of tools/render_accuracy_sets.sh (SRC, default /work/data/synth2/accuracy).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:?usage: tools/embedding_runs.sh RUN EMBEDDING:FEATURES:INPUTS...}
shift
SRC=${SRC:-/work/data/synth2/accuracy}
ROOT=$RUN-data
SCENES=74
for i in $(seq 0 $((SCENES - 1))); do
    [ -f "$SRC/train/$(printf scene_%05d "$i")/metadata.mat" ] || { echo "error: $SRC/train lacks scene $i (render it first)" >&2; exit 1; }
done
mkdir -p "$ROOT/train"
for f in model objects.csv splits.json synth_config.json test; do ln -sfn "$SRC/$f" "$ROOT/$f"; done
for i in $(seq 0 $((SCENES - 1))); do s=$(printf scene_%05d "$i"); ln -sfn "$SRC/train/$s" "$ROOT/train/$s"; done
if [ ! -d "$RUN/cache/train" ]; then
    python -m export.train data --run-dir "$RUN" --data-root "$ROOT" --precision bf16 --stage2-input-norm instance \
        --stage2-epochs 6 --threads 1
fi
if [ ! -f "$RUN/stage1.pt" ]; then
    python - "$RUN" <<'PY'
import json
import shutil
import sys
from pathlib import Path

from export.nets.from_onnx import stage1_from_onnx
from export.to_onnx import save_checkpoint

run = Path(sys.argv[1])
manifest = json.loads(Path("models/manifest.json").read_text())
# The shipped stage 1 as the run's own: its graph read back, its training record kept.
save_checkpoint(run / "stage1.pt", stage1_from_onnx("models"), "stage1", manifest["provenance"]["training"]["stage1"])
if not (run / "models").exists():
    shutil.copytree("models", run / "models")
PY
fi
for variant in "$@"; do
    IFS=: read -r embedding features inputs <<< "$variant"
    flags=(--run-dir "$RUN" --embedding "$embedding" --features "$features" --stage2-inputs "$inputs")
    python -m export.train stage2 "${flags[@]}" --threads 1
    python -m export.train export "${flags[@]}"
done
