# Targets: run (the smoke sweep: every experiment, statistics, figures, report), test (the fast
# tier: tests not marked slow), test-all (every test), bench (every benchmark suite at this
# machine's size into results/paper/bench/local, then the docs' tables), lint, clean.
# The virtual environment is built once, on first use, and rebuilt when pyproject.toml changes.

PYTHON ?= python3
# test processes (pytest-xdist); whole test files go to one process, so that module fixtures
# (the tiny sweep) are built once; compile is single-threaded, so two processes use two cores
TEST_WORKERS ?= 2
VENV   := .venv
VPY    := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: all run test test-all bench lint clean venv

all: test

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --upgrade pip
	$(VPY) -m pip install -e '.[dev]'
	touch $@

run: $(STAMP)
	$(VPY) -m experiments.sweep --preset smoke --out results/smoke_sweep

test: $(STAMP)
	$(VPY) -m pytest -m "not slow" -n $(TEST_WORKERS) --dist loadfile

test-all: $(STAMP)
	$(VPY) -m pytest -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(VPY) -m benchmarks run all --out results/paper/bench/local
	$(VPY) -m benchmarks report

lint: $(STAMP)
	$(VPY) -m ruff check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache results/smoke results/smoke_sweep
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -exec rm -rf {} +
