# Two commands set up a fresh machine and do the main jobs:
#   make run    set up, then run the main job
#   make test   set up, then run the test suite (and show each stop path is proven by a test)
VENV ?= .venv
PYTHON := $(VENV)/bin/python

.PHONY: setup run test lint study

setup:
	@VENV=$(VENV) scripts/setup.sh train,sim,sweep,teleop,dev

# The simulated car drives at the speed the model was trained at (its metadata says).
run: setup
	$(PYTHON) -m edge.models
	$(VENV)/bin/edge-run --model edge/sim/models/early-lstm.onnx --sim test-hall --laps 2 \
		--plot out/test-hall-early-lstm.png

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(PYTHON) -m pytest -q
	$(PYTHON) -m tools.mutate_stops

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

# The closed-loop study on equal terms: the six models x 3 seeds trained (one core each) while
# each trained one is driven through every condition at 5 laps; hours, resumable; results/study.
study: setup
	VENV=$(VENV) scripts/seed-study-train.sh out/seeds & VENV=$(VENV) scripts/seed-study-drive.sh out/seeds; wait
