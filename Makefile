# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.lio-installed
DEMO_OUT ?= lio_demo

.PHONY: install demo test test-slow lint bench wheel-check clean

# torch is pinned to the CPU wheel first (a bare `torch` would pull a multi-GB CUDA
# build); the project's own range `torch>=2.3` is then already satisfied.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test,lint]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/lio demo --out $(DEMO_OUT)

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m "not slow"

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m slow

# ruff (lint and format) over the tree, mypy over lio, network and filter (configured in pyproject.toml)
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# the wheel installed (not editable) in a fresh venv, lio run from an empty folder (CI runs it)
wheel-check:
	tools/check_wheel.sh $(PYTHON)

bench: $(STAMP)
	$(BIN)/python tools/bench_windows.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) build *.egg-info
