#!/usr/bin/env bash
# Depth aligned to color by the camera (librealsense's rs.align, then downscaled: what the
# bundled models use) against aligned at model resolution by the model's own graph
# (`edge-data build --depth-align-at model`), for one architecture (ARCH, default EARLY-LSTM):
# the same simulated drives recorded with the depth camera's own frames (DEPTH=unaligned
# scripts/sim-dataset.sh), three seeds trained on each at the open-loop sweep's protocol
# (scripts/open-loop-sweep.sh), every model driven LAPS laps (default 2) on test-hall and the
# three unseen layouts, and the comparison written to results/analysis/alignment/ARCH.md.
#
#   scripts/align-compare.sh [WORK_DIR [BASE_DIR]]   (defaults out/align and out/bundled)
#
# BASE_DIR holds the camera-aligned dataset (scripts/sim-dataset.sh). Resumable: every step keeps
# what it finished.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/align}
base=${2:-out/bundled}
bin=${VENV:-.venv}/bin
arch=${ARCH:-early-lstm}
ray=(--ray "${RAY:-local}")
[ "${RAY:-}" = none ] && ray=()
protocol=(--archs "$arch" --seeds 0 1 2 --split-per-seed --lrs 1e-3 --epochs 6 --patience 3 --batch-size 20
    --max-train-windows 200 --max-val-windows 200 "${ray[@]}")

DEPTH=unaligned scripts/sim-dataset.sh "$work"
scripts/sim-dataset.sh "$base"
# The camera-aligned side: BASE_DIR's recordings of the same drives (all of them, unless the
# unaligned generation was cut short).
[ -f "$work/dataset-camera/manifest.json" ] ||
    "$bin/edge-data" subset "$base/dataset" --like "$work/dataset" --out "$work/dataset-camera"
for way in camera model; do
    data=$work/dataset
    [ "$way" = camera ] && data=$work/dataset-camera
    OMP_NUM_THREADS=1 "$bin/edge-sweep" "$data" --out "$work/sweep-$way" "${protocol[@]}"
done
# The study names each model by its run directory: camera-sN and model-sN.
for seed in 0 1 2; do
    for way in camera model; do
        mkdir -p "$work/models/$way-s$seed"
        ln -sf "$(realpath "$work/sweep-$way/$arch-lr0.001-s$seed/best.pt")" "$work/models/$way-s$seed/best.pt"
    done
done
"$bin/python" -m edge.analysis closed-loop "$work"/models/*/best.pt --out "$work/closed-loop" \
    --laps "${LAPS:-2}" --conditions clean "unseen layout 1" "unseen layout 2" "unseen layout 3" "${ray[@]}"
"$bin/python" -m edge.analysis alignment --camera-sweep "$work/sweep-camera" --model-sweep "$work/sweep-model" \
    --study "$work/closed-loop/study.json" --arch "$arch" --out "results/analysis/alignment/$arch.md"
