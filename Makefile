# The two set-up commands of the README. Each one creates .venv and installs the project
# (pinned versions) the first time it runs.
#
# TORCH_INDEX: a wheel index to install torch from before the project, e.g. PyTorch's CPU
# index, https://download.pytorch.org/whl/cpu, so that a CPU-only Linux machine does not
# download the default (CUDA) build. Empty: pip's own index resolves torch==2.13.0.
PYTHON ?= python3
TORCH_INDEX ?=
VENV := .venv
BIN := $(VENV)/bin

.PHONY: run test lint slow e2e

$(BIN)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "tdm-mbrl needs Python 3.11 or newer (mujoco 4.0 does); this is " + sys.version.split()[0] + ": run make PYTHON=python3.11 ...")'
	@$(PYTHON) -c 'import ensurepip, venv' 2>/dev/null || { echo "$(PYTHON) has no venv/ensurepip module: on Debian/Ubuntu, apt install python3-venv"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
ifneq ($(TORCH_INDEX),)
	$(BIN)/python -m pip install --quiet --index-url $(TORCH_INDEX) torch==2.13.0
endif
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

run: $(BIN)/.installed  ## the main job: examples/mppi_pendulum.py with its defaults
	$(BIN)/python examples/mppi_pendulum.py

# Two pytest-xdist workers, one torch thread each (tests/conftest.py): the default suite's
# wall time on a 2-core machine. A single test file runs as well with plain pytest.
test: $(BIN)/.installed  ## the default test suite (slow tests excluded)
	$(BIN)/python -m pytest -n 2

slow: $(BIN)/.installed  ## the slow tests only
	$(BIN)/python -m pytest -n 2 -m slow

# The slow tests that show the product works end to end (CI runs every slow test):
# learned MPPI swings the pendulum up like exact MPPI, plan_with_value runs, and its saved
# world model and agent replay through the value ablation.
E2E := tests/test_slow_closed_loop.py tests/test_value_planning.py tests/test_value_ablation.py
e2e: $(BIN)/.installed  ## the slow end-to-end tests
	$(BIN)/python -m pytest -n 2 -m slow $(E2E)

lint: $(BIN)/.installed
	$(BIN)/ruff check . && $(BIN)/ruff format --check .
