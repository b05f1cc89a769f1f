#!/usr/bin/env bash
# Trains models on WORK_DIR/dataset with the recipe the bundled models and the study use (seed 0,
# lr 1e-3, early stop; half the training windows per epoch, for time on 2 cores): EARLY-LSTM
# and RGB-LSTM (the bundled two) up to 30 epochs, the others up to 8. Two at a time, one core
# each; a run interrupted is resumed, a finished one (WORK_DIR/runs/ARCH/done) is kept.
# Usage: scripts/train-models.sh WORK_DIR ARCH...   (logs in WORK_DIR/runs/ARCH.log)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:?usage: scripts/train-models.sh WORK_DIR ARCH...}
shift
bin=${VENV:-.venv}/bin
mkdir -p "$work/runs"

train() {
    local arch=$1 epochs=8 resume=""
    [ -f "$work/runs/$arch/done" ] && return
    case $arch in early-lstm|rgb-lstm) epochs=30 ;; esac
    [ -f "$work/runs/$arch/last.pt" ] && resume="--resume"
    OMP_NUM_THREADS=1 "$bin/edge-train" "$work/dataset" --arch "$arch" --out "$work/runs/$arch" --seed 0 \
        --epochs "$epochs" --max-train-windows 700 $resume > "$work/runs/$arch.log" 2>&1
    touch "$work/runs/$arch/done"
}

models=("$@")
for ((i = 0; i < ${#models[@]}; i += 2)); do
    pids=()
    for arch in "${models[@]:i:2}"; do train "$arch" & pids+=("$!"); done
    for pid in "${pids[@]}"; do wait "$pid"; done  # a failed run stops the script (set -e)
done
