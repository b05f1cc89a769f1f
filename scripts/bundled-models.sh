#!/usr/bin/env bash
# Reproduces the bundled EARLY-LSTM in edge/sim/models/: the randomized simulator data
# (scripts/sim-dataset.sh); EARLY-LSTM and RGB-LSTM trained side by side with the paper's recipe
# (scripts/train-models.sh); exported with the parity check; then each drives the test layout
# (the paper's hall, never trained on). About 1 h 15 min on 2 cores (the data ~12 min: rendering
# with three generators at once, then the dataset build; EARLY-LSTM ~1 h beside RGB-LSTM).
# On these halls RGB-LSTM stalls at the labels' mean (docs/reproducing-the-paper.md): it is
# exported beside the data, WORK_DIR/rgb-lstm.onnx, and the bundled RGB-LSTM stays the one of
# 17 December (git history: the same script on the narrower palette).
# Usage: scripts/bundled-models.sh [WORK_DIR]   (default out/bundled)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/bundled}
bin=${VENV:-.venv}/bin
mkdir -p "$work" edge/sim/models

"scripts/sim-dataset.sh" "$work"
scripts/train-models.sh "$work" early-lstm rgb-lstm
"$bin/edge-export" "$work/runs/early-lstm/best.pt" -o edge/sim/models/early-lstm.onnx
"$bin/edge-export" "$work/runs/rgb-lstm/best.pt" -o "$work/rgb-lstm.onnx"
for model in edge/sim/models/early-lstm.onnx "$work/rgb-lstm.onnx"; do
    "$bin/edge-run" --model "$model" --sim test-hall --laps 2 \
        --plot "$work/$(basename "$model" .onnx)-test-hall.png" || true  # a crash is a result, not a failure
done
"$bin/python" -m edge.train.plot "$work/runs/early-lstm" "$work/runs/rgb-lstm" --out results/training.png
