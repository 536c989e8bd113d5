# `make train` and `make test` set everything up on a fresh machine (Python 3.11 + pip) and then run.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-runtime
DEV    := $(VENV)/.installed

.PHONY: install train smoke test test-fast bench clean

# What running the method needs (`make train`, `make smoke`): the project and its dependencies.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e .
	touch $(STAMP)

# Everything (tests, notebooks, MediaPipe for `make bench`): the `dev` extras on top (26 s more from a fresh clone).
$(DEV): $(STAMP)
	$(PY) -m pip install --quiet -e ".[dev]"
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
