# Set-up and the two commands of the README. Everything runs in a local virtual environment.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
CONFIG ?= configs/five_agents.yaml

.PHONY: venv run test test-slow sweep-test lint bench docs clean

$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $@

venv: $(VENV)/.installed

run: venv            ## the main job: the five-agent experiment on its default config
	$(PY) -m aci.train --config $(CONFIG)

test: venv           ## the default suite (slow checks excluded)
	$(PY) -m pytest -q

test-slow: venv      ## only the long checks
	$(PY) -m pytest -q -m slow

$(VENV)/.sweep-installed: $(VENV)/.installed pyproject.toml constraints.txt
	$(PY) -m pip install -q -c constraints.txt -e '.[sweep]'
	touch $@

sweep-test: $(VENV)/.sweep-installed   ## installs Ray Tune and Optuna (.[sweep]); runs the sweep tests
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -m sweep tests/test_sweep.py

bench: venv          ## benchmarks against the NumPy and JAX baselines (benchmarks/results.md); QUICK=1 reduces
	$(PY) -m pip install -q -c constraints.txt -e '.[bench]'
	OMP_NUM_THREADS=1 $(PY) -m benchmarks.run $(if $(QUICK),--quick)

$(VENV)/.docs-installed: $(VENV)/.installed pyproject.toml constraints.txt
	$(PY) -m pip install -q -c constraints.txt -e '.[docs]'
	touch $@

docs: $(VENV)/.docs-installed  ## the documentation site (MkDocs, Material, mkdocstrings) into site/; warnings fail
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

lint: venv
	$(VENV)/bin/ruff check aci tests experiments benchmarks examples

clean:
	rm -rf $(VENV) runs site .pytest_cache
