# jgrasp: every target bootstraps its own virtual environment on first use.
#   make train EXP=quickstart     make the data if missing, train, evaluate
#   make test                     the whole test suite (CPU, tiny configs)
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
EXP ?= quickstart
ARGS ?=
CKPT ?=
SWEEP ?=

.PHONY: venv test lint data train eval sweep bench bench-data model-info montage export clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest tests -n 2 --dist loadgroup

lint: $(STAMP)
	$(VENV)/bin/ruff check jgrasp data_pipeline experiments tests

data: $(STAMP)
	$(PY) -m jgrasp.cli data --exp $(EXP) $(ARGS)

montage: $(STAMP)
	$(PY) -m jgrasp.cli montage --exp $(EXP) $(ARGS)

train: $(STAMP)
	$(PY) -m jgrasp.cli train --exp $(EXP) $(ARGS)

eval: $(STAMP)
	$(PY) -m jgrasp.cli eval --exp $(EXP) $(if $(CKPT),--ckpt $(CKPT)) $(ARGS)

sweep: $(STAMP)
	$(PY) -m jgrasp.cli sweep --sweep $(SWEEP) $(ARGS)

model-info: $(STAMP)
	$(PY) -m jgrasp.cli model-info --exp $(EXP) $(ARGS)

export: $(STAMP)
	$(PY) -m jgrasp.cli export --exp $(EXP) $(if $(CKPT),--ckpt $(CKPT)) $(ARGS)

bench-data: $(STAMP)
	$(PY) -m jgrasp.bench.data $(ARGS)

bench: $(STAMP)
	$(PY) -m jgrasp.bench.run_all $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
