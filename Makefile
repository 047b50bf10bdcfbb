# `make demo` and `make test` each bootstrap .venv in the repository root from nothing.
PY ?= python3
# The real RGB-D scenes beyond the shipped seg_a (tests/data.py): the folder holding
# tum_fr3_cabinet/seg_a, ...; unset, their tests skip and say so.
GMAC_REAL_DATA ?=
export GMAC_REAL_DATA
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
# pytest processes for `make test` (pytest-xdist; each test file runs whole in one of them)
TEST_WORKERS ?= 2

.PHONY: demo test lint typecheck unit bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# the SDK (clients/, its own distribution gmac-client) first: the service extra depends on it
$(STAMP): pyproject.toml clients/pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e ./clients -e ".[service]"
	touch $@

$(TEST_STAMP): pyproject.toml $(STAMP)
	$(BIN)/pip install --quiet -e ./clients -e ".[service,test,rerun,cluster]"
	test -x /usr/bin/chromium || (apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium chromium-driver) \
		|| echo "make: Debian chromium not installed: the browser tests will skip"
	touch $@

demo: $(STAMP)
	$(BIN)/gmac demo

lint: $(TEST_STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(TEST_STAMP)
	$(BIN)/mypy gmac_graph service clients/gmac_client

unit: $(TEST_STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test: lint typecheck unit

bench: $(STAMP)
	$(BIN)/python benchmarks/accuracy.py

clean:
	rm -rf $(VENV) build *.egg-info
