# Two commands for a fresh clone: `make demo` (a full simulated mission) and `make test` (lint + test suite).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint

$(BIN)/meca:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e ".[all]"

setup: $(BIN)/meca

demo: $(BIN)/meca
	$(BIN)/meca demo

lint: $(BIN)/meca
	$(BIN)/ruff check .

# The suite runs on every CPU (pytest-xdist; most tests wait on processes and sockets, so two workers on two
# cores nearly halve it). The HIL runs, the few tests that load every core and the real-time latency tests
# share one worker (tests/conftest.py, `--dist loadgroup`). `make test PYTEST_WORKERS=0` runs it in one process.
PYTEST_WORKERS ?= auto

test: lint
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup
