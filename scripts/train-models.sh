#!/usr/bin/env bash
# Trains models on WORK_DIR/dataset with the recipe the bundled models and the study use (seed 0,
# lr 1e-3, early stop; half the training windows per epoch, for time on 2 cores): EARLY-LSTM
# and RGB-LSTM (the bundled two) up to 30 epochs, the others up to 8. ZACN-LRC: seed 1 (seed 0
# stays at the labels' mean within 8 epochs), then up to 8 epochs more with the state carried
# from window to window (--carry-state, lr 5e-4, from that model): trained from zero states
# only, its LRC state drifts past the 16-frame windows on a drive (edge.analysis state).
# Two at a time, one core each; a run interrupted is resumed, a finished one
# (WORK_DIR/runs/ARCH/done) is kept.
# Usage: scripts/train-models.sh WORK_DIR ARCH...   (logs in WORK_DIR/runs/ARCH.log)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:?usage: scripts/train-models.sh WORK_DIR ARCH...}
shift
bin=${VENV:-.venv}/bin
mkdir -p "$work/runs"

run() {  # run NAME EPOCHS OPTION...: one edge-train run into WORK_DIR/runs/NAME, resumed or kept
    local name=$1 epochs=$2 resume=""
    shift 2
    [ -f "$work/runs/$name/done" ] && return
    [ -f "$work/runs/$name/last.pt" ] && resume="--resume"
    OMP_NUM_THREADS=1 "$bin/edge-train" "$work/dataset" --out "$work/runs/$name" --epochs "$epochs" \
        --max-train-windows 700 $resume "$@" > "$work/runs/$name.log" 2>&1
    touch "$work/runs/$name/done"
}

train() {
    local arch=$1
    case $arch in
        early-lstm|rgb-lstm) run "$arch" 30 --arch "$arch" --seed 0 ;;
        zacn-lrc)
            run "$arch-zero-state" 8 --arch "$arch" --seed 1
            run "$arch" 8 --arch "$arch" --seed 1 --lr 5e-4 --carry-state \
                --init-from "$work/runs/$arch-zero-state/best.pt" ;;
        *) run "$arch" 8 --arch "$arch" --seed 0 ;;
    esac
}

models=("$@")
for ((i = 0; i < ${#models[@]}; i += 2)); do
    pids=()
    for arch in "${models[@]:i:2}"; do train "$arch" & pids+=("$!"); done
    for pid in "${pids[@]}"; do wait "$pid"; done  # a failed run stops the script (set -e)
done
