# terralearn: two set-up commands on a fresh machine with only python3 and make.
#   make run   -> creates .venv, installs, runs terralearn reproduce (runs/reproduce/)
#   make test  -> creates .venv, installs with dev extras, runs ruff and the tests
#                 (all but those marked slow; make test-all runs every test)
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.cache/jax
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS ?= 0.5

.PHONY: run test test-all lint format bench bench-sim clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@ $(VENV)/.installed

run: $(VENV)/.installed
	$(BIN)/terralearn reproduce --force --out runs/reproduce

test: $(VENV)/.installed-dev
	$(BIN)/ruff check terralearn tests benchmarks
	$(BIN)/ruff format --check terralearn tests benchmarks
	$(BIN)/python -m pytest -n 2 --dist loadgroup -q $(TEST_SELECT)

# make test leaves out the tests marked slow (closed-loop demonstrations that compile a
# learner program of their own); make test-all runs every test
TEST_SELECT ?= -m "not slow"
test-all:
	$(MAKE) test TEST_SELECT=

lint: $(VENV)/.installed-dev
	$(BIN)/ruff check terralearn tests benchmarks

format: $(VENV)/.installed-dev
	$(BIN)/ruff format terralearn tests benchmarks
	$(BIN)/ruff check --fix terralearn tests benchmarks

$(VENV)/.installed-bench: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[bench]"
	touch $@ $(VENV)/.installed

# issue 6's suite (latency vs NumPy, throughput, identification vs scipy/pycma/evosax, memory)
bench: $(VENV)/.installed-bench
	$(BIN)/python -m benchmarks

bench-sim: $(VENV)/.installed
	$$(command -v taskset >/dev/null && echo taskset -c 0) $(BIN)/python -m benchmarks.bench_sim --out benchmarks/RESULTS-sim.md

clean:
	rm -rf $(VENV) .cache .pytest_cache
