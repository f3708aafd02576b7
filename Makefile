# ctrlbox: `make demo` and `make test` each set up everything on a fresh machine first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.ctrlbox-installed
PYTHON ?= python3

.PHONY: setup demo test test-slow readme-examples soak browser-deps bench bench-save acceptance-learned acceptance-identify identify-coverage grid grid-status report \
	pretrained \
	lint format clean

# torch==2.13.0 (the CPU build) must come first: anything that pulls torch later
# (stable-baselines3) would otherwise fetch a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[all]"
	$(VENV)/bin/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

setup: $(STAMP)

# The shipped DLSTM swings the emulated rig up through --target hw (demo.rrd), then the
# classical energy+lqr swing-up in simulation (demo-classical.rrd): scripts/demo.sh.
demo: $(STAMP)
	BIN=$(VENV)/bin scripts/demo.sh

test: $(STAMP) lint firmware
	$(PY) -m pytest -m "not slow" -rR  # -rR names any wall-clock test that needed a second try

test-slow: $(STAMP)
	$(PY) -m pytest -m slow

# Every shell example of README.md on a fresh clone of HEAD, except those tagged long or hardware
# (tests/docs/test_readme_examples.py; README_SOURCE=worktree adds the uncommitted changes).
README_SOURCE ?= head
readme-examples: $(STAMP)
	CTRLBOX_README_SOURCE=$(README_SOURCE) $(PY) -m pytest -m slow tests/docs/test_readme_examples.py

# 10 minutes of LQR at 250 Hz through the emulator; fails if RSS or latency grow (scripts/soak.py).
soak: $(STAMP)
	$(PY) scripts/soak.py --minutes 10

# What the headless viewer tests need (Debian): a Vulkan driver for `replay --screenshot`, and
# Chromium for the web viewer test; without them those tests skip and say why.
browser-deps:
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1 \
			chromium >/dev/null || echo "browser-deps: apt-get failed; those tests will skip"; \
	else echo "browser-deps: not root or not Debian; the viewer tests will skip"; fi

# BENCH="--only learned" (or env, rollout, controllers) runs a part; BENCH=--quick a short pass.
bench: $(STAMP)
	$(PY) benchmarks/run.py $(BENCH)

# The learned policies' per-step latency as JSON, for the report's inference-time figure.
bench-save: $(STAMP)
	$(PY) benchmarks/run.py --only learned --save analysis/results/latency.json

# The reproduction grid (experiments/paper.toml): datasets, then every cell at the cpu budget,
# at low priority, two cells at a time; resumable (run it again to continue). GRID="--only expert"
GRID ?=
grid: $(STAMP)
	$(VENV)/bin/ctrlbox grid datasets experiments/paper.toml
	nice -n 19 $(VENV)/bin/ctrlbox grid run experiments/paper.toml --budget cpu --workers 2 $(GRID)

grid-status: $(STAMP)
	$(VENV)/bin/ctrlbox grid status experiments/paper.toml --budget cpu

# The policies ctrlbox ships (learned/pretrained): six grid cells, then their weights copied in.
# PRETRAINED="--budget quick" tries it in a minute (the shipped set is then a quick one).
PRETRAINED ?=
pretrained: $(STAMP)
	$(VENV)/bin/ctrlbox grid datasets experiments/pretrained.toml
	nice -n 10 $(VENV)/bin/ctrlbox grid run experiments/pretrained.toml --only pretrained --workers 2 $(PRETRAINED)
	$(VENV)/bin/ctrlbox grid ship experiments/pretrained.toml $(PRETRAINED)

# The reproduction report from the committed result files (seconds): report/REPORT.md
report: $(STAMP)
	$(VENV)/bin/ctrlbox report --experiment experiments/paper.toml --budget cpu --out report

# The learned-policy acceptance runs: hours of CPU (a GPU is used when there is one).
acceptance-learned: $(STAMP)
	BIN=$(VENV)/bin scripts/learned_acceptance.sh

# System identification on three emulated rigs (issue 19): ten minutes of two cores.
acceptance-identify: $(STAMP)
	$(VENV)/bin/python scripts/identify_acceptance.py

# How often identify's 95 % intervals cover the truth: 60 noisy excitations of one rig, as
# docs/results/identify-coverage-weak-motor.json (about an hour on two cores; resumable).
identify-coverage: $(STAMP)
	$(VENV)/bin/python scripts/identify_acceptance.py --coverage 60 --rig $(or $(RIG),weak-motor)

# The reference firmware and its simulated bench (hw/firmware). Its Debian tools are installed
# when missing and possible (as root, as CI runs); where they cannot be had, the MCU tests skip
# and say why, and nothing else needs them.
.PHONY: firmware
firmware: $(STAMP)
	@$(MAKE) -s --no-print-directory -C hw/firmware deps
	@if $(MAKE) -s --no-print-directory -C hw/firmware tools-ok >/dev/null 2>&1; then \
		$(MAKE) -s --no-print-directory -C hw/firmware MAVGEN_PYTHON=$(abspath $(PY)) firmware bench; \
	else \
		echo "firmware: not built ($$($(MAKE) -s --no-print-directory -C hw/firmware tools-ok 2>&1)); the MCU tests will skip"; \
	fi

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .ruff_cache demo.rrd demo-classical.rrd
