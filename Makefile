# Robot Conga. `make demo` runs the default scenario, `make test` runs everything CI runs.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SCENARIO ?= deploy/scenarios/tb3_conga.toml

export RERUN_ANALYTICS = 0
export RERUN_TELEMETRY_ENABLED = false

.PHONY: all install lint typecheck test test-fast demo bench clean

all: test

$(BIN)/python:
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip setuptools wheel

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $@

install: $(STAMP)

lint: install
	$(BIN)/ruff check shared services tests
	$(BIN)/ruff format --check shared services tests

typecheck: install
	$(BIN)/mypy shared/conga

test: lint typecheck
	$(BIN)/python -m pytest -q

test-fast: install
	$(BIN)/python -m pytest -q -m "not integration"

demo: install
	$(BIN)/conga demo $(SCENARIO)

bench: install
	$(BIN)/conga bench

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
