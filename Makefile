# The two commands: `make demo` (the main job on the embedded default) and `make test`.
# DIFFCLOTH_VENV picks the virtual environment (default .venv; CI builds a new one).
DIFFCLOTH_VENV ?= .venv
export DIFFCLOTH_VENV
PY := $(DIFFCLOTH_VENV)/bin/python
LATEST_VENV := .venv-latest
CPP_SOURCES = $(shell git ls-files 'csrc/*.h' 'csrc/*.cpp' 'tests/cpp/*.h' 'tests/cpp/*.cpp' 2>/dev/null || find csrc tests/cpp -name '*.h' -o -name '*.cpp')

.PHONY: setup test test-fast test-latest constraints demo bench reproduce reproduce-quick lint format clean

setup:
	@bash scripts/setup.sh

# The suite runs its test files on TEST_WORKERS processes (pytest-xdist; the cores, at most 4;
# TEST_WORKERS=0 runs it in this process alone).
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); [ $$n -gt 4 ] && n=4; echo $$n)
PYTEST_WORKERS = $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

test: setup lint
	$(PY) -m pytest -q $(PYTEST_WORKERS) tests

# The suite without the tests marked slow (minutes instead of the full run).
test-fast: setup
	$(PY) -m pytest -q $(PYTEST_WORKERS) -m "not slow" tests

# The suite against the newest release of every Python package (a virtual environment of its
# own, .venv-latest, upgraded each time): run it now and then to see a coming break early.
test-latest:
	DIFFCLOTH_VENV=$(LATEST_VENV) DIFFCLOTH_CONSTRAINTS= DIFFCLOTH_UPGRADE=1 bash scripts/setup.sh
	$(LATEST_VENV)/bin/python -m pytest -q $(PYTEST_WORKERS) tests

# Pin constraints.txt to the versions of .venv-latest (after `make test-latest` passed).
constraints:
	bash scripts/update_constraints.sh $(LATEST_VENV)

demo: setup
	$(PY) experiments/demo.py

bench: setup
	$(PY) benchmarks/bench_step.py

# Rerun every experiment and benchmark that README.md and docs/ quote into results/reproduce/
# (one JSON per part, reproduce.json with the machine and the commit; ARGS=--quick for the
# reduced run, ARGS="--only NAME ..." for some parts). Then
# `$(PY) experiments/reproduce.py --update-docs --from results/reproduce` rewrites the tables.
reproduce: setup
	$(PY) experiments/reproduce.py $(ARGS)

reproduce-quick: setup
	$(PY) experiments/reproduce.py --quick $(ARGS)

# Style: ruff on the Python, clang-format (check mode) on the C++.
lint: setup
	$(PY) -m ruff check diffcloth tests experiments benchmarks examples
	@echo "clang-format --dry-run --Werror <the C++ sources>"
	@$(DIFFCLOTH_VENV)/bin/clang-format --dry-run --Werror $(CPP_SOURCES)

# Rewrite the C++ in the project's style.
format: setup
	$(DIFFCLOTH_VENV)/bin/clang-format -i $(CPP_SOURCES)

clean:
	rm -rf build *.egg-info diffcloth/_C*.so
