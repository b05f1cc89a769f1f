# Shared by the scripts here (sourced, not run); they set `bin` to the venv's bin first.

# built DATASET: the dataset is there and its build finished (an interrupted build leaves its
# manifest with complete: false; a manifest from before the flag was complete).
built() {
    [ -f "$1/manifest.json" ] && "$bin/python" -c \
        'import json, sys; sys.exit(not json.load(open(sys.argv[1])).get("complete", True))' "$1/manifest.json"
}
