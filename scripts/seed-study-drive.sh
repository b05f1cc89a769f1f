#!/usr/bin/env bash
# Drives every model scripts/seed-study-train.sh trained through the study as soon as it is
# trained: at 5 laps, every condition (the paper's at its scale, the drops curve, the car's delay,
# the out-of-distribution family declared before any result), two drives at a time, into
# WORK_DIR/study (one study: its report covers every seed). Waits for models still training; a
# finished model is not driven again (the study keeps its rows). After each pass the study is
# published to results/study (report, tables, study.json, crash maps, the exported models in
# models/: a later run on another machine drives them from there). Then the noise to failure.
# Usage: scripts/seed-study-drive.sh WORK_DIR   (runs beside the training; ends when all are driven)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:?usage: scripts/seed-study-drive.sh WORK_DIR}
bin=${VENV:-.venv}/bin
names=()
for seed in 0 1 2; do
    for arch in late-cfc dcn-lstm early-lstm zacn-lrc rgb-lstm rgb-cfc; do names+=("$arch-s$seed"); done
done
mkdir -p "$work/study"
publish() {  # the study as it stands, into results/study
    find results/study -maxdepth 1 -type f -delete 2>/dev/null || true
    mkdir -p results/study/models
    cp "$work/study"/{report.md,table.md,verdicts.md,study.json} "$work/study"/*.png results/study/
    cp "$work/study"/*.onnx results/study/models/
    for extra in noise-to-failure.json noise-to-failure-results.json noise-to-failure.png; do
        [ -f "$work/study/$extra" ] && cp "$work/study/$extra" results/study/
    done
    return 0
}
while true; do
    ready=() left=0
    for name in "${names[@]}"; do
        [ -f "$work/study/$name.driven" ] && continue
        left=$((left + 1))
        [ -f "$work/runs/$name/done" ] && ready+=("$name")
    done
    [ "$left" -eq 0 ] && break
    if [ ${#ready[@]} -eq 0 ]; then sleep 60 && continue; fi
    checkpoints=()
    for name in "${ready[@]}"; do checkpoints+=("$work/runs/$name/best.pt"); done
    nice -n 5 "$bin/python" -m edge.analysis closed-loop "${checkpoints[@]}" --out "$work/study" --laps 5 \
        --drops-curve --on-unseen-layouts --delays --declared-ood --ray local
    for name in "${ready[@]}"; do touch "$work/study/$name.driven"; done
    publish
done
# Then the noise until each model fails, past the paper's 0.3 (the study's own noise drives reused).
checkpoints=()
for name in "${names[@]}"; do checkpoints+=("$work/runs/$name/best.pt"); done
nice -n 5 "$bin/python" -m edge.analysis noise-to-failure "${checkpoints[@]}" --out "$work/study" --laps 5
publish
