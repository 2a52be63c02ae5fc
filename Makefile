# flexarm-jax: `make test` and `make tune` set everything up from a clean clone.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev

# Python caches each module it compiles (.pyc, under .venv): an environment that turns this
# off (PYTHONDONTWRITEBYTECODE) makes every process the tests and the tuner start compile
# JAX's modules again (measured on the 2-core VM: 3.3 s per start without the cache, 1.2 s
# with it).
export PYTHONDONTWRITEBYTECODE :=

.PHONY: venv test lint format tune tune-compare tune-pareto tune-optimum tune-grid tune-rig reproduce bench clean

# The package and its runtime dependencies (what `make tune` needs); the test and dev tools on
# top for `make test`, the notebooks and the benchmarks. --no-compile: pip would byte-compile
# every module of every package it installs (measured on the 2-core VM: 37 s with, 14 s without
# for the runtime set); Python compiles the modules a command imports when it first imports them.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --no-compile -e .
	touch $(STAMP)

$(DEV_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --no-compile -e ".[dev]"
	touch $(DEV_STAMP)

venv: $(DEV_STAMP)

test: $(DEV_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q -n 2 --dist loadfile

lint: $(DEV_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(DEV_STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# notebooks/NN_name.ipynb from their jupytext sources notebooks/NN_name.py (outputs stripped)
.PHONY: notebooks
notebooks: $(DEV_STAMP)
	$(PY) notebooks/sync.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache results

tune: $(STAMP)
	$(PY) optimize/tune_gains.py

# the three seeds side by side, each in its own process; then the page from their results
COMPARE := $(PY) optimize/studies/compare.py --config optimize/studies/compare.toml --out results/tune-compare
tune-compare: $(STAMP)
	mkdir -p results/tune-compare
	for s in 0 1 2; do $(COMPARE) --seed $$s --seeds 1 --doc results/tune-compare/seed$$s.md > results/tune-compare/seed$$s.log 2>&1 & done; wait
	$(COMPARE) --seed 0 --seeds 3 --doc docs/tuning_results.md

tune-pareto: $(STAMP)
	$(PY) optimize/studies/pareto.py --config optimize/studies/pareto.toml

tune-optimum: $(STAMP)
	$(PY) optimize/studies/judge_optimum.py

tune-grid: $(STAMP)
	$(PY) optimize/studies/judge_grid.py --points 21 --half-width 1.0 --box 41 --basin-points 21 --below 0.039

tune-rig: $(STAMP)
	$(PY) optimize/tune_gains.py --config optimize/rig.toml --out results/tune-rig
	$(VENV)/bin/flexarm stress --tuned $$(test -d results/tune && echo results/tune,)results/tune-rig --out results/tune-rig/stress.json --plot results/tune-rig/stress.png

reproduce: $(STAMP)
	$(VENV)/bin/flexarm reproduce --out docs --preset both

bench: $(DEV_STAMP)
	$(PY) benchmarks/run.py
