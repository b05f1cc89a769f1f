#!/usr/bin/env bash
# Depth alignment decided at the study's scale: EARLY-LSTM (ARCH) trained at the bundled recipe
# (scripts/train-models.sh) on the same simulated drives recorded with the depth camera's own
# frames and aligned at model resolution (DEPTH=unaligned scripts/sim-dataset.sh into
# WORK_DIR/drives; WORK_DIR/dataset its recordings in BASE_DIR/dataset's order, so that the split
# by recording gives both models the same training, validation and test drives), driven
# through every condition of the study (LAPS laps, default 5, the paper's noise and drops on the
# unseen layouts too), and compared open and closed loop with the bundled model, trained on
# camera-aligned depth (BASE_DIR/runs/ARCH/best.pt), whose drives are in CAMERA_STUDY (a study.json
# with that model's rows under the name ARCH; the one this was run with: git show
# bd8876e:results/study/study.json):
# results/analysis/alignment/ARCH-study.md. About 2 h on 2 cores (data ~25 min, training ~1 h
# on one core as scripts/train-models.sh runs it, drives ~35 min).
#
#   scripts/align-study.sh [WORK_DIR [BASE_DIR]]   (defaults out/unaligned and out/bundled)
#
# Resumable: the data, the trained model and the finished drives are kept.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/unaligned}
base=${2:-out/bundled}
bin=${VENV:-.venv}/bin
arch=${ARCH:-early-lstm}

DEPTH=unaligned scripts/sim-dataset.sh "$work/drives"
[ -f "$work/dataset/manifest.json" ] ||
    "$bin/edge-data" subset "$work/drives/dataset" --like "$base/dataset" --out "$work/dataset"
scripts/train-models.sh "$work" "$arch"
"$bin/python" -m edge.analysis closed-loop "$work/runs/$arch/best.pt" --out "$work/study" \
    --laps "${LAPS:-5}" --drops-curve --on-unseen-layouts --ray "${RAY:-local}"
"$bin/python" -m edge.analysis alignment --camera-run "$base/runs/$arch/best.pt" "${CAMERA_STUDY:?give the study.json of the camera-aligned model}" \
    --model-run "$work/runs/$arch/best.pt" "$work/study/study.json" \
    --out "results/analysis/alignment/$arch-study.md"
