# flexarm-jax: `make test` and `make tune` set everything up from a clean clone.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test lint format tune tune-compare tune-compare-full tune-optimum tune-grid tune-rig reproduce bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q -n 2 --dist loadfile

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# notebooks/NN_name.ipynb from their jupytext sources notebooks/NN_name.py (outputs stripped)
.PHONY: notebooks
notebooks: $(STAMP)
	$(PY) notebooks/sync.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache results

tune: $(STAMP)
	$(PY) optimize/tune_gains.py

tune-compare: $(STAMP)
	$(PY) optimize/tune_gains.py --compare --config optimize/compare.toml --seeds 6 --out results/tune-compare --doc docs/tuning_results.md

tune-compare-full: $(STAMP)
	$(PY) optimize/tune_gains.py --compare --seed 3 --seeds 3 --out results/tune-compare-full --doc docs/tuning_results_full.md

tune-optimum: $(STAMP)
	$(PY) optimize/judge_optimum.py

tune-grid: $(STAMP)
	$(PY) optimize/judge_grid.py --points 21 --half-width 1.0

tune-rig: $(STAMP)
	$(PY) optimize/tune_gains.py --config optimize/rig.toml --out results/tune-rig
	$(VENV)/bin/flexarm stress --tuned $$(test -d results/tune && echo results/tune,)results/tune-rig --out results/tune-rig/stress.json --plot results/tune-rig/stress.png

reproduce: $(STAMP)
	$(VENV)/bin/flexarm reproduce --out docs --preset both

bench: $(STAMP)
	$(PY) benchmarks/run.py
