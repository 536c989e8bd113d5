# `make train` and `make test` set everything up on a fresh machine (Python 3.11 + pip) and then run.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-runtime
DEV    := $(VENV)/.installed

.PHONY: install train smoke test test-fast bench clean

# What running the method needs (`make train`, `make smoke`): the project and its dependencies, byte-compiled as far
# as a run imports them (handpose.utils.precompile; this target took 68 s from nothing, 91 s with pip compiling all
# 13 400 files, on a 2-vCPU EPYC).
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --no-compile -e .
	$(PY) -m handpose.utils.precompile
	touch $(STAMP)

# Everything (tests, notebooks, MediaPipe for `make bench`): the `dev` extras on top, then every file of the
# environment byte-compiled on all cores.
$(DEV): $(STAMP)
	$(PY) -m pip install --quiet --no-compile -e ".[dev]"
	$(PY) -m handpose.utils.precompile --all
	touch $(DEV)

install: $(DEV)

## the main job: stages on the embedded hand model and synthetic data
train: $(STAMP)
	$(PY) -m handpose.train $(ARGS)

smoke: $(STAMP)
	$(PY) -m handpose.train +experiment=smoke $(ARGS)

## the whole test suite (what CI runs)
# one pytest-xdist worker per usable core; tests sharing a module fixture stay on one worker (tests/conftest.py)
PYTEST := WANDB_MODE=disabled $(PY) -m pytest -q -n auto --dist loadgroup

test: $(DEV)
	$(PYTEST) $(ARGS)

test-fast: $(DEV)
	$(PYTEST) -m "not slow" $(ARGS)

bench: $(DEV)
	$(PY) -m handpose.bench $(ARGS)

clean:
	rm -rf outputs multirun .pytest_cache
