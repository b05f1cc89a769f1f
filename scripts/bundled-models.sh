#!/usr/bin/env bash
# Reproduces the bundled models in edge/sim/models/: expert drives on the five training
# layouts (both directions, 424×240 camera, DART-style perturbations), a dataset downscaled 2×
# to the paper's 212×120 input, EARLY-LSTM and RGB-LSTM trained with the paper's recipe
# (seed 0, lr 1e-3, early stop), exported with the parity check, then each drives the test
# layout. About an hour of CPU on 2 cores (rendering ~12 min, each training 15-30 min).
# The committed models saw 14,190 frames: the completed laps only. The generator now also marks
# the partial lap at the end of each drive, so a rerun trains on ~10 % more frames.
# Usage: scripts/bundled-models.sh [WORK_DIR]   (default out/bundled)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/bundled}
bin=${VENV:-.venv}/bin
mkdir -p "$work" edge/sim/models

[ -d "$work/episodes" ] || "$bin/python" -m edge.sim generate --out "$work/episodes" --laps 1 --width 424 --height 240
[ -f "$work/dataset/manifest.json" ] || "$bin/edge-data" build "$work/episodes" --out "$work/dataset" --downscale 2
for arch in early-lstm rgb-lstm; do
    resume=""
    [ -f "$work/runs/$arch/last.pt" ] && resume="--resume"
    "$bin/edge-train" "$work/dataset" --arch "$arch" --out "$work/runs/$arch" --seed 0 --epochs 30 $resume
    "$bin/edge-export" "$work/runs/$arch/best.pt" -o "edge/sim/models/$arch.onnx"
    "$bin/edge-run" --model "edge/sim/models/$arch.onnx" --sim test-hall --laps 2 --duty 0.09 \
        --plot "$work/$arch-test-hall.png" || true  # a crash is a result, not a failure
done
"$bin/python" -m edge.train.plot "$work/runs/early-lstm" "$work/runs/rgb-lstm" --out results/training.png
