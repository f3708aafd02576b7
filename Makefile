# ctrlbox: `make demo` and `make test` each set up everything on a fresh machine first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.ctrlbox-installed
PYTHON ?= python3

.PHONY: setup demo test test-slow bench acceptance-learned lint format clean

# torch==2.13.0 (the CPU build) must come first: anything that pulls torch later
# (stable-baselines3) would otherwise fetch a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[all]"
	$(VENV)/bin/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ctrlbox run --controller energy --handover lqr --task swingup --episodes 3 \
		--record demo.rrd
	@echo "open it with: $(VENV)/bin/ctrlbox replay demo.rrd"

test: $(STAMP) lint
	$(PY) -m pytest -m "not slow"

test-slow: $(STAMP)
	$(PY) -m pytest -m slow

# BENCH="--only learned" (or env, rollout, controllers) runs a part; BENCH=--quick a short pass.
bench: $(STAMP)
	$(PY) benchmarks/run.py $(BENCH)

# The learned-policy acceptance runs: hours of CPU (a GPU is used when there is one).
acceptance-learned: $(STAMP)
	BIN=$(VENV)/bin scripts/learned_acceptance.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .ruff_cache demo.rrd
