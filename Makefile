# One command each: `make test` runs the tests, `make demo` runs the end-to-end demo.
# Both create .venv on first use. torch==2.13.0 (CPU) is installed first so nothing can
# pull a CUDA build; peers (MAPIE, crepes, TorchCP) go in too so cross-checks run.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test lint bench demo clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[torch,dev,bench]'
	# TorchCP: --no-deps, else it pulls a CUDA torch; its import needs these two.
	$(PY) -m pip install -q -c constraints.txt --no-deps torchcp==1.2.1
	$(PY) -m pip install -q -c constraints.txt transformers torch-geometric
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q hcp tests

lint: $(STAMP)
	$(VENV)/bin/ruff check hcp tests benchmarks

bench: $(STAMP)
	$(PY) benchmarks/bench_core.py

demo: $(STAMP)
	$(VENV)/bin/hcp demo --out demo_out

clean:
	rm -rf $(VENV) demo_out bench_out
