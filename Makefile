# gem-workbench — `make verify` (the main job) and `make test`; both set themselves up.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
GEMWB := $(VENV)/bin/gemwb
PROFILE ?= full
export MPLBACKEND := Agg

.PHONY: setup test lint lab docs verify reference bench tradeoff packings clean

setup: $(VENV)/.installed
	@bash .ci/install-engines

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	bash .ci/retry $(PY) -m pip install -q --retries 10 --upgrade pip
	bash .ci/retry $(PY) -m pip install -q --retries 10 --resume-retries 10 -e '.[test]'
	@touch $@

test: setup lint
	$(PY) -m pytest -q

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check gem tests

# the notebooks in JupyterLab from the venv (installs the [notebooks] extra on first use)
lab: $(VENV)/.installed
	@test -x $(VENV)/bin/jupyter-lab || $(PY) -m pip install -q -e '.[notebooks]'
	$(VENV)/bin/jupyter-lab reports/notebooks

# regenerate the scene-key tables of docs/formats.md from the schema
docs: $(VENV)/.installed
	$(PY) -m gem.core.scenedoc docs/formats.md

packings: setup
	$(GEMWB) pack fcc14 -o reference_runs/packings/fcc14.csv
	$(GEMWB) pack random141 --seed 1 -o reference_runs/packings/random141.csv
	$(GEMWB) pack fcc_block --cells 3 -o reference_runs/packings/fcc_block.csv
	$(GEMWB) pack random --n 1000 --seed 1 -o reference_runs/packings/random1k.csv
	$(GEMWB) pack random --n 10000 --seed 1 -o reference_runs/packings/random10k.csv  # ~1.5 min

verify: setup
	$(PY) -m gem.studies.verify --profile $(PROFILE)

reference: setup
	$(PY) -m gem.studies.verify --profile $(PROFILE) --update-reference

# BENCH_ARGS=--generate also makes the 10⁵-sphere random packing first (about 42 min, cached)
bench: setup
	$(PY) -m gem.studies.bench $(BENCH_ARGS)

tradeoff: setup
	$(PY) -m gem.studies.tradeoff

clean:
	rm -rf runs .pytest_cache
