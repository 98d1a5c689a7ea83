# Quick start: `make demo` and `make test` do all set-up on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: demo test install install-dev clean bench results

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.installed-dev: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e '.[dev]'
	touch $@ $(VENV)/.installed

install: $(VENV)/.installed
install-dev: $(VENV)/.installed-dev

demo: install
	$(BIN)/rcmact demo sample_data --out demo_out

test: install-dev
	$(BIN)/python -m pytest

# docs/tables/: the paper's tables rendered from the grid's records in results/ (docs/reproduce.md)
results: install
	$(BIN)/rcmact report --results results --format markdown --out docs/tables

bench: install
	$(BIN)/python benchmarks/bench_data_stages.py

clean:
	rm -rf demo_out .pytest_cache
