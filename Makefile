# The two commands: `make demo` (the main job on the embedded default) and `make test`.
PY := .venv/bin/python
CPP_SOURCES = $(shell git ls-files 'csrc/*.h' 'csrc/*.cpp' 'tests/cpp/*.h' 'tests/cpp/*.cpp' 2>/dev/null || find csrc tests/cpp -name '*.h' -o -name '*.cpp')

.PHONY: setup test demo bench lint format clean

setup:
	@bash scripts/setup.sh

test: setup lint
	$(PY) -m pytest -q tests

demo: setup
	$(PY) experiments/demo.py

bench: setup
	$(PY) benchmarks/bench_step.py

# Style: ruff on the Python, clang-format (check mode) on the C++.
lint: setup
	$(PY) -m ruff check diffcloth tests experiments benchmarks examples
	@echo "clang-format --dry-run --Werror <the C++ sources>"
	@.venv/bin/clang-format --dry-run --Werror $(CPP_SOURCES)

# Rewrite the C++ in the project's style.
format: setup
	.venv/bin/clang-format -i $(CPP_SOURCES)

clean:
	rm -rf build *.egg-info diffcloth/_C*.so
