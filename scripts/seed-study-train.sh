#!/usr/bin/env bash
# The study's models on equal terms (issue: the study as evidence): the six closed-loop
# architectures × seeds 0, 1, 2, every run on the same dataset (scripts/sim-dataset.sh), the same
# split (split seed 0: the same test recordings for all) and the same budget:
#   1. from zero states: lr 1e-3, at most 10 epochs of 700 random 16-frame windows, patience 3;
#   2. then the state carried from window to window (--carry-state, truncated BPTT: a drive is
#      thousands of frames), lr 5e-4, from 1's best model, at most 4 epochs, patience 3.
# Runs go JOBS at a time (default 2), one core each, seed 0 of every model first; each finished run is kept
# (WORK_DIR/runs/ARCH-sSEED/done), an interrupted one resumes. Logs: WORK_DIR/runs/NAME.log.
# Usage: scripts/seed-study-train.sh WORK_DIR [ARCH-sSEED ...]   (default: all 18)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:?usage: scripts/seed-study-train.sh WORK_DIR [ARCH-sSEED ...]}
shift
bin=${VENV:-.venv}/bin
mkdir -p "$work/runs"
[ -f "$work/dataset/manifest.json" ] || scripts/sim-dataset.sh "$work"

run() {  # run NAME EPOCHS OPTION...: one edge-train run into WORK_DIR/runs/NAME, resumed or kept
    local name=$1 epochs=$2 resume=""
    shift 2
    [ -f "$work/runs/$name/done" ] && return
    [ -f "$work/runs/$name/last.pt" ] && resume="--resume"
    OMP_NUM_THREADS=1 nice -n 5 "$bin/edge-train" "$work/dataset" --out "$work/runs/$name" \
        --epochs "$epochs" --patience 3 --max-train-windows 700 $resume "$@" > "$work/runs/$name.log" 2>&1
    touch "$work/runs/$name/done"
}

train() {  # train ARCH-sSEED
    local name=$1 arch=${1%-s*} seed=${1##*-s}
    run "$name-zero-state" 10 --arch "$arch" --seed "$seed"
    run "$name" 4 --arch "$arch" --seed "$seed" --lr 5e-4 --carry-state \
        --init-from "$work/runs/$name-zero-state/best.pt"
}

names=("$@")
if [ ${#names[@]} -eq 0 ]; then  # the slow pair, the middle one, the quick one; seed by seed
    for seed in 0 1 2; do
        for arch in late-cfc dcn-lstm early-lstm zacn-lrc rgb-lstm rgb-cfc; do names+=("$arch-s$seed"); done
    done
fi
running=0
for name in "${names[@]}"; do  # JOBS at a time: the next starts as soon as one ends
    train "$name" &
    running=$((running + 1))
    if [ "$running" -ge "${JOBS:-2}" ]; then wait -n; running=$((running - 1)); fi  # a failed run stops the script
done
wait
