#!/usr/bin/env bash
# The paper's open-loop table for all 20 architectures × 3 seeds on the randomized simulator data
# (scripts/sim-dataset.sh), at a budget two cores can carry: lr 1e-3 and no per-image
# normalization for every model (the paper's search over lr × normalization × padding is
# `edge-sweep --paper-protocol --ray auto`, a cluster's job), each seed its own train/val/test
# split (the paper's), batch 20, early stop after 3 epochs without a better validation loss (the
# paper's), at most 6 epochs of 200 random 16-frame windows, validation on 200 windows spread
# evenly over the validation recordings, the test on every test window. Two runs at a time, one
# core each: about 6 minutes a run, ~3 hours for the 60 (estimated from the cost of a training step).
#
# Resumable across machines: the table is published to results/analysis/sweep/ after every run,
# and the runs in it are not trained again, even where their run directories are gone (a new
# machine continues from the published table alone). The table says which runs have not finished.
# Usage: scripts/open-loop-sweep.sh [WORK_DIR]   (default out/bundled; the sweep in WORK_DIR/sweep)
#        RAY=none scripts/open-loop-sweep.sh     (one run at a time, on one core)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/bundled}
bin=${VENV:-.venv}/bin

ray=(--ray "${RAY:-local}")  # two runs at a time here (local), or a cluster's address
[ "${RAY:-}" = none ] && ray=()
scripts/sim-dataset.sh "$work"
frames=$("$bin/python" -c "import json, sys; m = json.load(open(sys.argv[1])); print(len(m['recordings']), sum(r['frames'] for r in m['recordings']))" "$work/dataset/manifest.json")
OMP_NUM_THREADS=1 "$bin/edge-sweep" "$work/dataset" --out "$work/sweep" --publish results/analysis/sweep \
    --seeds 0 1 2 --split-per-seed --lrs 1e-3 --epochs 6 --patience 3 --batch-size 20 \
    --max-train-windows 200 --max-val-windows 200 "${ray[@]}" \
    --note "Randomized simulator data (scripts/sim-dataset.sh: ${frames% *} recordings, ${frames#* } frames, 424×240 ÷ 2, area filter); each seed its own 60/20/20 split of the recordings; lr 1e-3, no normalization; batch 20, patience 3, at most 6 epochs of 200 random 16-frame windows, validation on 200 windows spread over the validation recordings, the test on all test windows (scripts/open-loop-sweep.sh)."
"$bin/python" -m tools.refresh_docs
