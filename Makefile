# Two entry points for a fresh machine (see README.md):
#   make demo   runs the main job on bundled example data
#   make test   checks the import layers (.importlinter), then runs the full test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/activate: pyproject.toml
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[dev]"
	touch $(BIN)/activate

.PHONY: venv demo test bench
venv: $(BIN)/activate

demo: venv
	$(BIN)/python -m fitting.demo --out results/demo

test: venv
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -n 2 --dist loadfile -q --durations=15 tests

bench: venv
	$(BIN)/python -m benchmarks.hanging66
