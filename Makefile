# The two commands of a fresh machine:  make demo  |  make test
# Everything installs into .venv from requirements.lock (exact pins, torch CPU build 2.13.0).

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Headless: nothing in tests renders; the demo's recordings don't render either (rerun primitives).
export MUJOCO_GL ?= disable
export PYTHONHASHSEED = 0
# Test processes (pytest-xdist): one per CPU by default; TEST_WORKERS=0 runs in this process.
TEST_WORKERS ?= auto

.PHONY: demo test test-slow test-all lint bench clean

$(STAMP): requirements.lock setup.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $@

## make demo: set up, then run the whole SMERL protocol on nav2d, 3 seeds at a small budget (~7 min on 2 cores, install included)
demo: $(STAMP)
	$(PY) -m launchers.reproduce --task=nav2d --preset=demo --root=runs/demo

## make test: set up, then the default test suite (fast; slow learning checks excluded)
test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" -n $(TEST_WORKERS)

## make test-slow: the slow learning checks only (CI runs them too)
test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow -n $(TEST_WORKERS)

test-all: test test-slow

lint: $(STAMP)
	$(VENV)/bin/ruff check .

## make bench: throughput benchmarks (print figures; assert nothing)
bench: $(STAMP)
	$(PY) benchmarks/env_throughput.py
	$(PY) benchmarks/train_throughput.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
