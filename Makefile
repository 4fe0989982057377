# Robot Conga. `make demo` runs the default scenario, `make test` runs everything CI runs.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SCENARIO ?= deploy/scenarios/tb3_conga.toml
# The Laikago's MPC controller (the optional `laikago` extra). Its sdist bundles a pybind11 too old for
# Python 3.11, so it is built once, against a current pybind11, into a local wheel cache.
WHEELS   := wheels
LAIKAGO_PKG := motion-imitation==0.0.6
LAIKAGO_STAMP := $(VENV)/.laikago

export RERUN_ANALYTICS = 0
export RERUN_TELEMETRY_ENABLED = false

.PHONY: all install laikago netns-tools lint typecheck test test-fast demo sim bench bench-quick clean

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

$(LAIKAGO_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q "pybind11>=2.12" wheel setuptools
	if ! ls $(WHEELS)/motion_imitation-0.0.6-*.whl >/dev/null 2>&1; then \
	  inc=$$($(BIN)/python -c 'import pybind11; print(pybind11.get_include())') && \
	  CFLAGS="-I$$inc" CXXFLAGS="-I$$inc" $(BIN)/python -m pip wheel -q --no-build-isolation \
	    --no-deps -w $(WHEELS) $(LAIKAGO_PKG); \
	fi
	$(BIN)/python -m pip install -q --no-deps --no-index --find-links $(WHEELS) $(LAIKAGO_PKG)
	touch $@

laikago: $(LAIKAGO_STAMP)

lint: install
	$(BIN)/ruff check shared services tests
	$(BIN)/ruff format --check shared services tests

typecheck: install
	$(BIN)/mypy shared/conga

# The multi-host test (tests/integration/test_multihost.py) builds network namespaces and drops
# packets with nftables: both need root, as CI has. Without nft the test fails and says why.
netns-tools:
	@command -v nft >/dev/null 2>&1 || apt-get install -y -q nftables >/dev/null 2>&1 || \
	  (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q nftables >/dev/null 2>&1) || \
	  echo "warning: could not install nftables (needs root); the multi-host test will fail"

test: lint typecheck laikago netns-tools
	$(BIN)/python -m pytest -q

test-fast: install laikago
	$(BIN)/python -m pytest -q -m "not integration"

demo: install
	$(BIN)/conga launch $(SCENARIO)

sim: install
	$(BIN)/conga sim $(SCENARIO)

# Benchmarks (~25 min here; bench-quick ~3 min): tables on stdout, numbers in bench/results.json.
bench: install laikago
	$(BIN)/conga bench

bench-quick: install laikago
	$(BIN)/conga bench --quick

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
