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

# The suite runs in two parts. First everything but the real-time tests, on every CPU (pytest-xdist; most tests
# wait on processes and sockets, so two workers on two cores nearly halve it; the tests that load every core
# share one worker, `--dist loadgroup`). Then the `realtime` tests (HIL runs, agent tick and watchdog latency
# bounds; tests/conftest.py) one at a time, so no other test's processes take the cores from them. Both parts
# always run; the target fails if either does. `make test PYTEST_WORKERS=0` runs the first part in one process.
PYTEST_WORKERS ?= auto

test: lint
	status=0; \
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup -m "not realtime" || status=$$?; \
	$(BIN)/python -m pytest -q -m realtime || status=$$?; \
	exit $$status
