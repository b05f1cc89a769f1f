#!/usr/bin/env bash
# The closed-loop study from nothing to its report: the randomized simulator data
# (scripts/sim-dataset.sh), the paper's closed-loop models trained on it (EARLY-LSTM and RGB-LSTM
# as bundled; LATE-CfC and RGB-CfC; ZACN-LRC and DCN-LSTM with MODELS=paper), TinyLidarNet, then
# every condition driven through `edge-run --sim` and the report in results/study/ (the table in
# README.md and docs/reproducing-the-paper.md is regenerated from it).
#
#   scripts/study.sh [WORK_DIR]            (default out/bundled; finished steps are kept)
#   LAPS=5 SCALE=paper RAY=auto scripts/study.sh
#
# LAPS: laps per condition (default 5, the paper's pass rule). SCALE=paper: the noise and drops
# conditions also on the three unseen layouts. RAY: local (default), auto or host:port, the
# drives as Ray tasks. On these 2 cores: data ~25 min, training ~2 h, the 1-lap study ~45 min;
# 5 laps at the paper's scale is a Ray cluster's job (~16 h of rendering on one core).
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/bundled}
bin=${VENV:-.venv}/bin
laps=${LAPS:-5}
models=(early-lstm rgb-lstm late-cfc rgb-cfc)
[ "${MODELS:-}" = paper ] && models+=(zacn-lrc dcn-lstm)

scripts/sim-dataset.sh "$work"
scripts/train-models.sh "$work" "${models[@]}"
if [ ! -f "$work/lidar/tinylidarnet.onnx" ]; then
    "$bin/python" -m edge.baselines lidar-data --out "$work/lidar/scans.npz"
    "$bin/python" -m edge.baselines lidar-train "$work/lidar/scans.npz" --out "$work/lidar"
fi
scale=()
[ "${SCALE:-}" = paper ] && scale=(--on-unseen-layouts)
checkpoints=()
for arch in "${models[@]}"; do checkpoints+=("$work/runs/$arch/best.pt"); done
"$bin/python" -m edge.analysis closed-loop "${checkpoints[@]}" --lidar "$work/lidar/tinylidarnet.onnx" \
    --out "$work/study" --laps "$laps" --drops-curve --ray "${RAY:-local}" "${scale[@]}"
# The curated part (report, table, rows, figures) goes to results/; telemetry stays in WORK_DIR.
mkdir -p results/study
cp "$work/study"/{report.md,table.md,study.json} "$work/study"/*.png results/study/
"$bin/python" scripts/refresh_docs.py
