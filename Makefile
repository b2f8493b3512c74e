# gralb_jax: make install | train | eval | test | bench
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
ENV ?= hc_disabled
ALGO ?= grbal
PRESET ?= small
SEED ?= 0
WORKDIR ?= runs/$(ENV)_$(ALGO)_$(PRESET)_s$(SEED)
ARGS ?=
CHECKPOINT ?= $(WORKDIR)
TASKS ?=
EPISODES ?=

.PHONY: install train eval test bench lint

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

install: $(PY)
	$(PY) -m pip install -q -e ".[test]"

train:
	$(PY) -m gralb_jax.train --env $(ENV) --algo $(ALGO) --preset $(PRESET) --workdir $(WORKDIR) seed=$(SEED) $(ARGS)

eval:
	$(PY) -m gralb_jax.eval --checkpoint $(CHECKPOINT) $(if $(TASKS),--tasks $(TASKS)) $(if $(EPISODES),--episodes $(EPISODES))

test:
	$(PY) -m pytest tests

bench:
	$(PY) -m benchmarks.run $(ARGS)

lint:
	$(PY) -m ruff check gralb_jax tests benchmarks experiments
