#!/usr/bin/env bash
# Lanczos against the area filter, end to end (docs/benchmarks.md, "A faster filter"): the
# simulator's randomized data (scripts/sim-dataset.sh, the area filter) built a second time with
# --filter lanczos,
# EARLY-LSTM trained on each with the bundled models' recipe for seeds 0, 1, 2, the six driven
# through the closed-loop study (1 lap per condition), both filters measured side by side by
# edge-bench, and the comparison written to results/filters/. About 2.5 hours on 2 cores.
# Usage: scripts/filters.sh [WORK_DIR]   (default out/filters; finished steps are kept)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-out/filters}
bin=${VENV:-.venv}/bin
mkdir -p "$work"

"scripts/sim-dataset.sh" "$work"
source scripts/lib.sh
built "$work/dataset-lanczos" ||
    "$bin/edge-data" build "$work/episodes" --out "$work/dataset-lanczos" --downscale 2 --filter lanczos
for seed in 0 1 2; do
    pids=()
    for filter in lanczos area; do
        data="$work/dataset"; [ "$filter" = lanczos ] && data="$work/dataset-lanczos"
        run="$work/$filter-s$seed"
        [ -f "$run/done" ] && continue
        resume=""; [ -f "$run/last.pt" ] && resume="--resume"
        (OMP_NUM_THREADS=1 "$bin/edge-train" "$data" --arch early-lstm --out "$run" --seed "$seed" \
            --epochs 30 --max-train-windows 700 $resume && touch "$run/done") &
        pids+=("$!")
    done
    for pid in "${pids[@]}"; do wait "$pid"; done
done
models=()
for filter in lanczos area; do for seed in 0 1 2; do models+=("$work/$filter-s$seed/best.pt"); done; done
"$bin/python" -m edge.analysis closed-loop "${models[@]}" --out "$work/study" --laps 1 --ray local \
    --conditions clean 'noise 0.1' 'noise 0.2' 'noise 0.3' 'drops (23 of 30 fps)' 'out of distribution' \
    'dark hall' 'light beam' carpet 'transparent wall' 'pipes removed' 'unseen layout 1' \
    'unseen layout 2' 'unseen layout 3' 'noise 0.2, unseen layout 2' 'noise 0.3, unseen layout 2'
"$bin/edge-bench" --models early-lstm --explore early-lstm --out "$work/bench"
"$bin/python" scripts/filter_comparison.py --runs "$work" --study "$work/study" \
    --bench "$work/bench/results.json" --out results/filters
