#!/usr/bin/env bash
# The closed-loop study from nothing to its report: the randomized simulator data (only if a model
# is to be trained: scripts/sim-dataset.sh), TinyLidarNet, then the paper's closed-loop models
# trained on the data two at a time (EARLY-LSTM and RGB-LSTM as bundled, not trained here; LATE-CfC
# and RGB-CfC; ZACN-LRC and DCN-LSTM), each pair driven through `edge-run --sim` in every condition
# as soon as it is trained, and the report copied to results/study/ after each pair (the table in
# README.md and docs/reproducing-the-paper.md is regenerated from it).
#
#   scripts/study.sh [WORK_DIR]            (default out/bundled; finished steps are kept)
#   LAPS=5 SCALE=paper RAY=auto scripts/study.sh
#
# LAPS: laps per condition (default 5, the paper's pass rule). SCALE=paper: the paper's noise and
# drops also on the three unseen layouts. MODELS=bundled: only the bundled two; MODELS="late-cfc
# rgb-cfc": those (models already in WORK_DIR/study keep their rows: to extend the shipped study
# rather than redo it, copy results/study to WORK_DIR/study first). RAY: local
# (default: two drives at a time here), auto or host:port, the drives as Ray tasks. Everything
# resumes: an interrupted run continues where it stopped (trained models and finished drives
# are kept), and the report says which drives have not run yet. The models trained are kept in
# results/study/models/ARCH.onnx and driven from there by later runs (delete one to train it
# again); the bundled EARLY-LSTM and RGB-LSTM are driven from edge/sim/models/.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/bundled}
bin=${VENV:-.venv}/bin
laps=${LAPS:-5}
models=(early-lstm rgb-lstm late-cfc rgb-cfc zacn-lrc dcn-lstm)
if [ "${MODELS:-}" = bundled ]; then models=(early-lstm rgb-lstm); elif [ -n "${MODELS:-}" ]; then read -ra models <<< "$MODELS"; fi
scale=()
[ "${SCALE:-}" = paper ] && scale=(--on-unseen-layouts)

kept() {  # the model to drive as it is: trained by an earlier sitting, or bundled
    if [ -f "results/study/models/$1.onnx" ]; then echo "results/study/models/$1.onnx"
    elif [ -f "edge/sim/models/$1.onnx" ]; then echo "edge/sim/models/$1.onnx"  # scripts/bundled-models.sh
    fi
}
for arch in "${models[@]}"; do  # the training data, only if a model is to be trained
    if [ -z "$(kept "$arch")" ]; then scripts/sim-dataset.sh "$work"; break; fi
done
lidar=()  # TinyLidarNet, unless the study already holds its drives
if ! grep -qs '"model": "tinylidarnet"' "$work/study/study.json"; then
    if [ ! -f "$work/lidar/tinylidarnet.onnx" ]; then
        "$bin/python" -m edge.baselines lidar-data --out "$work/lidar/scans.npz"
        "$bin/python" -m edge.baselines lidar-train "$work/lidar/scans.npz" --out "$work/lidar"
    fi
    lidar=(--lidar "$work/lidar/tinylidarnet.onnx")
fi
checkpoints=()
for ((i = 0; i < ${#models[@]}; i += 2)); do
    trained=()
    for arch in "${models[@]:i:2}"; do
        model=$(kept "$arch")
        if [ -n "$model" ]; then checkpoints+=("$model"); else trained+=("$arch") && checkpoints+=("$work/runs/$arch/best.pt"); fi
    done
    [ ${#trained[@]} -eq 0 ] || scripts/train-models.sh "$work" "${trained[@]}"
    "$bin/python" -m edge.analysis closed-loop "${checkpoints[@]}" "${lidar[@]}" \
        --out "$work/study" --laps "$laps" --drops-curve --ray "${RAY:-local}" "${scale[@]}"
    # The curated part (report, table, rows, figures, the models) goes to results/; telemetry
    # stays in WORK_DIR. The models let a later sitting (out/ lost) drive on without training.
    find results/study -maxdepth 1 -type f -delete && mkdir -p results/study/models
    cp "$work/study"/{report.md,table.md,study.json} "$work/study"/*.png results/study/
    for arch in "${trained[@]}"; do cp "$work/study/$arch.onnx" results/study/models/; done
    "$bin/python" -m tools.refresh_docs
done
