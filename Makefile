# lasercal: `make demo` sets everything up and calibrates the bundled demo session; `make test` sets up and runs the
# whole test suite (what CI runs); `make test-fast` the fast lane for development (no tests marked slow);
# `make lint` checks the code with ruff (its rules are in pyproject.toml).
.PHONY: setup demo test test-fast lint bench clean-venv

VENV := .venv
PY := $(VENV)/bin/python
# Two test workers (this machine and CI have 2 cores); `make test WORKERS=` runs in one process.
WORKERS := -n 2 --dist loadgroup

setup:
	@bash tools/setup.sh

demo: setup
	@$(PY) tools/demo.py

test: setup
	@$(PY) -m pytest -q $(WORKERS)

test-fast: setup
	@$(PY) -m pytest -q $(WORKERS) -m "not slow"

lint: setup
	@$(PY) -m ruff check .

clean-venv:
	rm -rf $(VENV)
