# The two commands: `make demo` (the main job on the embedded default) and `make test`.
PY := .venv/bin/python

.PHONY: setup test demo bench lint clean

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

clean:
	rm -rf build *.egg-info diffcloth/_C*.so
