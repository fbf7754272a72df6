# cwbc: set up a local virtual environment, run the demo, run the tests.
# Every target is idempotent: a second `make setup` does nothing unless
# pyproject.toml or this Makefile changed.

PYTHON ?= python3
VENV   ?= .venv
TORCH_SPEC ?= torch==2.13.0
L4CASADI_SPEC ?= l4casadi==2.0.0
# l4casadi 2.0.0 builds with the classic scikit-build; 1.0.0 (released after 2026-11) fails
# to find the library it has just built ("No such file or directory: 'l4casadi/libl4casadi.so'")
SKBUILD_SPEC ?= scikit-build>=0.17,<1
export CMAKE_POLICY_VERSION_MINIMUM = 3.5

BIN   := $(VENV)/bin
STAMP := $(VENV)/.cwbc-setup-stamp
DEMO_OUT ?= results/demo

.PHONY: setup demo test test-slow test-all lint format bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install "$(TORCH_SPEC)"
	$(BIN)/python -m pip install setuptools wheel "$(SKBUILD_SPEC)" cmake ninja
	$(BIN)/python -m pip install -e ".[dev]"
	$(BIN)/python -c "import l4casadi" 2>/dev/null || \
		$(BIN)/python -m pip install --no-build-isolation "$(L4CASADI_SPEC)"
	$(BIN)/python -c "import cwbc, casadi, torch, torchdiffeq, l4casadi; print('cwbc setup ok: torch', torch.__version__, 'casadi', casadi.__version__)"
	touch $(STAMP)

demo: setup
	$(BIN)/cwbc simulate --scenario circle --trials 4 --jobs 2 --out $(DEMO_OUT)

test: setup
	$(BIN)/python -m pytest -q

# ruff (lint and format check) over the code, mypy (strict on the physics and control layers; see pyproject.toml)
LINT_PATHS := cwbc cwbc_cli tests examples benchmarks
lint: setup
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)
	$(BIN)/mypy

format: setup
	$(BIN)/ruff check --fix $(LINT_PATHS)
	$(BIN)/ruff format $(LINT_PATHS)

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

test-all: setup
	$(BIN)/python -m pytest -q -m "slow or not slow"

bench: setup
	$(BIN)/python -c "import pytorch_mppi" 2>/dev/null || $(BIN)/python -m pip install "pytorch-mppi==0.9.1"
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/bench_model.py
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/bench_plant.py
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/bench_mppi.py

clean:
	rm -rf $(VENV) build .pytest_cache results
