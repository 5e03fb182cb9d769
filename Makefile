# Set-up and the two commands of the README. Everything runs in a local virtual environment.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
CONFIG ?= configs/five_agents.yaml

.PHONY: venv run test test-slow lint bench clean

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

bench: venv          ## benchmarks against the NumPy and JAX baselines (benchmarks/results.md); QUICK=1 reduces
	$(PY) -m pip install -q -c constraints.txt -e '.[bench]'
	OMP_NUM_THREADS=1 $(PY) -m benchmarks.run $(if $(QUICK),--quick)

lint: venv
	$(VENV)/bin/ruff check aci tests experiments benchmarks

clean:
	rm -rf $(VENV) runs .pytest_cache
