# The two set-up commands of the README. Each one creates .venv and installs the project
# (CPU build of torch, pinned) the first time it runs.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: run test lint slow

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

run: $(BIN)/.installed  ## the main job: examples/mppi_pendulum.py with its defaults
	$(BIN)/python examples/mppi_pendulum.py

test: $(BIN)/.installed  ## the default test suite (slow tests excluded)
	$(BIN)/python -m pytest

slow: $(BIN)/.installed  ## the slow tests only
	$(BIN)/python -m pytest -m slow

lint: $(BIN)/.installed
	$(BIN)/ruff check . && $(BIN)/ruff format --check .
