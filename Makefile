# Targets: run (the smoke sweep: every experiment, statistics, figures, report), test (the fast
# tier: tests not marked slow), test-all (every test), lint, clean.
# The virtual environment is built once, on first use, and rebuilt when pyproject.toml changes.

PYTHON ?= python3
VENV   := .venv
VPY    := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: all run test test-all lint clean venv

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
	$(VPY) -m pytest -m "not slow"

test-all: $(STAMP)
	$(VPY) -m pytest

lint: $(STAMP)
	$(VPY) -m ruff check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache results/smoke results/smoke_sweep
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -exec rm -rf {} +
