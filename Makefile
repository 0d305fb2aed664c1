# Two entry points for a fresh machine (Python 3.11):
#   make demo   - set up .venv and run the main job at its small default (the highway
#                 pipeline: funnels -> ES prior -> PAC-Bayes bound -> evaluation, ~6 min)
#   make lane-change - the quick Drake demo: the car closed loop and its three primitives
#   make test   - set up .venv and run the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed

.PHONY: setup demo lane-change test lint clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PIP) install --upgrade pip
	# torch first, pinned: this release is a local CPU build; an unpinned torch pulls several GB.
	$(PIP) install torch==2.13.0
	$(PIP) install -e ".[dev,ray]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	MPLBACKEND=Agg $(VENV)/bin/drake-funnels pipeline --scenario highway --scale small --out out/demo

lane-change: $(STAMP)
	MPLBACKEND=Agg $(PY) diagrams/car_lane_change.py --out out/lane_change

test: $(STAMP)
	MPLBACKEND=Agg $(PY) -m pytest -q tests

lint: $(STAMP)
	$(VENV)/bin/ruff check drake_funnels tests tools diagrams examples

clean:
	rm -rf $(VENV) out
