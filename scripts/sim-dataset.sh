#!/usr/bin/env bash
# The simulator's training data, as the bundled models and the study use it: expert drives with
# domain randomization (every drive in a hall drawn afresh: pipe colour, floor, light, walls,
# clutter, exposure, white balance; camera height and pitch jittered) on the five training
# layouts and fifteen procedural ones (training seeds only, bends down to the car's turning
# limit), both directions, 424×240 camera on the GL renderer,
# DART-style perturbations; then a dataset downscaled 2× to the paper's 212×120 input with the
# area filter (block means: a fraction of Lanczos's cost on the car's CPU; docs/benchmarks.md).
# test-hall, ood-hall and the unseen layouts gen-test-1…3 stay out. About 20 minutes on 2 cores.
# Usage: scripts/sim-dataset.sh WORK_DIR   (writes WORK_DIR/episodes and WORK_DIR/dataset; kept if there)
#        DEPTH=unaligned scripts/sim-dataset.sh WORK_DIR   (the same drives, the depth camera's own
#        frames, the dataset aligned at model resolution: --depth-align-at model)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:?usage: scripts/sim-dataset.sh WORK_DIR}
bin=${VENV:-.venv}/bin
depth=() align=()
[ "${DEPTH:-}" = unaligned ] && depth=(--depth-unaligned) && align=(--depth-align-at model)
mkdir -p "$work"
# The episodes are only the dataset's source (tens of GB): a built dataset needs none.
source scripts/lib.sh
if ! built "$work/dataset" && [ ! -d "$work/episodes" ]; then
    pids=()
    "$bin/python" -m edge.sim generate --out "$work/episodes.partial" --laps 1 --randomize --seed 0 "${depth[@]}" &
    pids+=("$!")
    for seed in 1 2; do  # procedural layouts 1100-1104 and 1200-1209
        "$bin/python" -m edge.sim generate --out "$work/episodes.partial" --laps 1 --randomize \
            --seed "$seed" --tracks --layouts $((seed * 5)) "${depth[@]}" &
        pids+=("$!")
    done
    for pid in "${pids[@]}"; do wait "$pid"; done  # any failing stops the script (set -e)
    mv "$work/episodes.partial" "$work/episodes"
fi
built "$work/dataset" || "$bin/edge-data" build "$work/episodes" --out "$work/dataset" --downscale 2 \
    --filter area "${align[@]}"
