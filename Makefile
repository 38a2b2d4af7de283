# Every target bootstraps .venv from this project's own files, so a fresh clone needs
# nothing but python3 (3.11 or newer) and access to the package registry.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: venv demo lint test test-fast bench figures clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# Fly the simulated vehicle to (5, 5) and print the autopilot's timing report.
demo: $(STAMP)
	$(BIN)/python -m gcs_cli.demo

# Lint: ruff over the tree, mypy strict on the core and the wire (pyproject.toml says which files).
lint: $(STAMP)
	$(BIN)/python -m ruff check .
	$(BIN)/python -m mypy

# The whole test suite, every tier, after the lint (what .ci/run calls): the fast tier on both
# cores, then the tests that start processes one at a time (they share loopback ports and time).
test: lint test-fast
	$(BIN)/python -m pytest -q -m process

# The fast tier: unit tests and in-process loops, no processes started (under a minute).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m "not process"

# Benchmarks print their figures and write docs/data/*.json; docs/benchmarks.md is rendered from them.
bench: $(STAMP)
	mkdir -p docs/data
	$(BIN)/python benchmarks/controller_step.py --json docs/data/controller_step.json
	$(BIN)/python benchmarks/sim_speed.py --json docs/data/sim_speed.json
	$(BIN)/python benchmarks/sitl_flight.py --json docs/data/sitl_flight.json
	$(BIN)/python benchmarks/hostile_flood.py --json docs/data/hostile_flood.json
	$(BIN)/python benchmarks/render_docs.py

# The paper's experiments (Figs. 2-5): PNGs and paper_figures.json in out/figures.
figures: $(STAMP)
	$(BIN)/python benchmarks/paper_figures.py --out out/figures

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
