#!/usr/bin/env bash
# Reproduces the bundled models in edge/sim/models/: the randomized simulator data
# (scripts/sim-dataset.sh); EARLY-LSTM and RGB-LSTM trained side by side with the paper's recipe
# (scripts/train-models.sh); exported with the parity check; then each drives the test layout
# (the paper's hall, never trained on). About 1 hour on 2 cores (the data ~20 min: rendering
# with three generators at once, then the dataset build; the two trainings ~35 min side by side).
# Usage: scripts/bundled-models.sh [WORK_DIR]   (default out/bundled)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/bundled}
bin=${VENV:-.venv}/bin
mkdir -p "$work" edge/sim/models

"scripts/sim-dataset.sh" "$work"
scripts/train-models.sh "$work" early-lstm rgb-lstm
for arch in early-lstm rgb-lstm; do
    "$bin/edge-export" "$work/runs/$arch/best.pt" -o "edge/sim/models/$arch.onnx"
    "$bin/edge-run" --model "edge/sim/models/$arch.onnx" --sim test-hall --laps 2 \
        --plot "$work/$arch-test-hall.png" || true  # a crash is a result, not a failure
done
"$bin/python" -m edge.train.plot "$work/runs/early-lstm" "$work/runs/rgb-lstm" --out results/training.png
