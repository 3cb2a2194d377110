# One command each: `make test` runs the tests, `make demo` runs the end-to-end demo.
# Both create .venv on first use. torch==2.13.0 (CPU) is installed first so nothing can
# pull a CUDA build; MAPIE and crepes go in too so the cross-checks run (TorchCP: make bench).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PEERS := $(VENV)/.peers
DOCS_STAMP := $(VENV)/.docs

.PHONY: venv test lint typecheck docs docs-figures wheel-check bench bench-all demo clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[torch,dev,bench]'
	@# The distribution was named "hcp" before it became hcp-conformal: drop a stale one.
	@if $(PY) -m pip show -q hcp >/dev/null 2>&1; then $(PY) -m pip uninstall -q -y hcp; \
	    $(PY) -m pip install -q --no-deps -e .; fi
	touch $(STAMP)

# TorchCP (benchmark peer only): --no-deps, else it pulls a CUDA torch; its package import
# needs transformers and torch-geometric (and torchsort, stood in by the benchmark).
$(PEERS): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt --no-deps torchcp==1.2.1
	$(PY) -m pip install -q -c constraints.txt transformers torch-geometric
	touch $(PEERS)

# Sphinx, numpydoc, MyST and the theme (the docs extra), on top of the test environment.
$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[torch,dev,bench,docs]'
	touch $(DOCS_STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q hcp tests

lint: $(STAMP)
	$(VENV)/bin/ruff check hcp tests benchmarks docs/conf.py .ci/wheel_smoke.py

typecheck: $(STAMP)
	$(PY) -m mypy

# The documentation site into docs/_build/html (warnings are errors: a broken link fails).
docs: $(DOCS_STAMP)
	$(PY) -m sphinx -W --keep-going -q -b html docs docs/_build/html

# The demo figures shown in docs/demo.md: a default `make demo` run (seed 0), copied to
# docs/figures/ (committed, small). Re-run it when the demo changes.
DOCS_FIGURES := fig4_occupied_alpha fig4_tradeoff fig5_scale_sweep fig_scene fig_training \
	fig_risk_per_scan
docs-figures: demo
	mkdir -p docs/figures
	for f in $(DOCS_FIGURES); do cp demo_out/$$f.png docs/figures/; done

# Build sdist + wheel, install the wheel in a clean venv, test that installed copy.
wheel-check: $(STAMP)
	bash .ci/wheel_check.sh

# Every benchmark (core, stream, dask, pgc, demo), then benchmarks/RESULTS.md; exits non-zero
# if any failed (its error is in RESULTS.md). About 4 minutes on an idle 2-core AMD EPYC, 10 on a 2-core 2 GHz Xeon.
bench: $(PEERS)
	$(PY) -m benchmarks

bench-all: bench

demo: $(STAMP)
	$(VENV)/bin/hcp demo --out demo_out

clean:
	rm -rf $(VENV) demo_out bench_out docs/_build docs/api dist build
