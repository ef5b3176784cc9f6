# gem-workbench — `make verify` (the main job) and `make test`; both set themselves up.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
GEMWB := $(VENV)/bin/gemwb
PROFILE ?= full
export MPLBACKEND := Agg

.PHONY: setup test verify reference bench tradeoff packings clean

setup: $(VENV)/.installed
	@bash .ci/install-engines

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $@

test: setup
	$(PY) -m pytest -q

packings: setup
	$(GEMWB) pack fcc14 -o reference_runs/packings/fcc14.csv
	$(GEMWB) pack random141 --seed 1 -o reference_runs/packings/random141.csv

verify: setup
	$(PY) -m gem.verify --profile $(PROFILE)

reference: setup
	$(PY) -m gem.verify --profile $(PROFILE) --update-reference

bench: setup
	$(PY) -m gem.bench

tradeoff: setup
	$(PY) -m gem.tradeoff

clean:
	rm -rf runs .pytest_cache
