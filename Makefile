# Robot Conga. `make demo` runs the default scenario, `make test` runs everything CI runs.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SCENARIO ?= deploy/scenarios/tb3_conga.toml

export RERUN_ANALYTICS = 0
export RERUN_TELEMETRY_ENABLED = false

.PHONY: all install lint typecheck test test-fast demo sim clean

all: test

$(BIN)/python:
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip setuptools wheel

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e ".[dev]"
	# Rerun's viewer/CLI read their analytics opt-out from the user config, not the environment.
	$(BIN)/rerun analytics disable >/dev/null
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
	$(BIN)/conga launch $(SCENARIO)

sim: install
	$(BIN)/conga sim $(SCENARIO)

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
