# gralb_jax: make install | train | eval | test | lint | bench | scaling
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

.PHONY: install train eval test bench scaling lint millirobot reproduce figures

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

install: $(PY)
	$(PY) -m pip install -q -e ".[test]"

# ENV=millirobot trains from data files; an empty dataset folder is first filled from the simulated robot.
train:
	$(PY) -m gralb_jax.train --env $(ENV) --algo $(ALGO) --preset $(PRESET) --workdir $(WORKDIR) \
	  $(if $(filter millirobot,$(ENV)),--collect-sim) seed=$(SEED) $(ARGS)

# The simulated-robot study: collect, train GrBAL and MB, Table 1 and Figs. 5-6 into results/.
millirobot:
	$(MAKE) train ENV=millirobot ALGO=grbal
	$(MAKE) train ENV=millirobot ALGO=mb
	$(PY) -m gralb_jax.robot evaluate --grbal runs/millirobot_grbal_$(PRESET)_s$(SEED) \
	  --mb runs/millirobot_mb_$(PRESET)_s$(SEED) --out results/millirobot_$(PRESET)

# The paper's experiment grid (resumable: existing cells are skipped), then its figures and README.
SEEDS ?= 3
reproduce:
	$(PY) -m experiments.reproduce --preset $(PRESET) --seeds $(SEEDS) --out results/$(PRESET) $(ARGS)
	$(PY) -m experiments.figures results/$(PRESET)

figures:
	$(PY) -m experiments.figures results/$(PRESET)

eval:
	$(PY) -m gralb_jax.eval --checkpoint $(CHECKPOINT) $(if $(TASKS),--tasks $(TASKS)) $(if $(EPISODES),--episodes $(EPISODES))

# One worker per core; a test file stays on one worker so its module fixtures are built once.
test:
	$(PY) -m pytest -n auto --dist loadfile --no-loadscope-reorder tests

bench:
	$(PY) -m benchmarks.run $(ARGS)

# Weak scaling over the visible devices (on the CPU: XLA_FLAGS=--xla_force_host_platform_device_count=N).
scaling:
	$(PY) -m benchmarks.scaling $(ARGS)

# ruff, and the architecture contract of pyproject.toml (each layer imports only from those below it).
lint:
	$(PY) -m ruff check gralb_jax tests benchmarks experiments
	$(VENV)/bin/lint-imports
	$(PY) -m experiments.check_links
