# lasercal: `make demo` sets everything up and calibrates the bundled demo session; `make test` sets up and runs the
# whole test suite (what CI runs); `make test-fast` the fast lane for development (no tests marked slow);
# `make lint` checks the code with ruff (its rules are in pyproject.toml).
.PHONY: setup demo test test-fast lint bench clean-venv

VENV := .venv
PY := $(VENV)/bin/python

setup:
	@bash tools/setup.sh

demo: setup
	@$(PY) tools/demo.py

test: setup
	@$(PY) -m pytest -q

test-fast: setup
	@$(PY) -m pytest -q -m "not slow"

lint: setup
	@$(PY) -m ruff check .

clean-venv:
	rm -rf $(VENV)
