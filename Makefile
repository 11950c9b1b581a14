# lasercal: `make demo` sets everything up and calibrates the bundled demo session; `make test` sets up and tests.
.PHONY: setup demo test bench clean-venv

VENV := .venv
PY := $(VENV)/bin/python

setup:
	@bash tools/setup.sh

demo: setup
	@$(PY) tools/demo.py

test: setup
	@$(PY) -m pytest -q

clean-venv:
	rm -rf $(VENV)
