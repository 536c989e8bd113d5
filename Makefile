# `make train` and `make test` set everything up on a fresh machine (Python 3.11 + pip) and then run.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install train smoke test test-fast bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

## the main job: stages on the embedded hand model and synthetic data
train: $(STAMP)
	$(PY) -m handpose.train $(ARGS)

smoke: $(STAMP)
	$(PY) -m handpose.train +experiment=smoke $(ARGS)

## the whole test suite (what CI runs)
test: $(STAMP)
	WANDB_MODE=disabled $(PY) -m pytest -q $(ARGS)

test-fast: $(STAMP)
	WANDB_MODE=disabled $(PY) -m pytest -q -m "not slow" $(ARGS)

bench: $(STAMP)
	$(PY) -m handpose.bench $(ARGS)

clean:
	rm -rf outputs multirun .pytest_cache
