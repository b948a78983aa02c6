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
ONNX ?=
INPUT ?=
SOURCE ?= synthetic

.PHONY: venv test lint data montage export-yolo train eval sweep bench bench-data bench-train model-info clean \
	export predict bench-infer stream system-report config

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest tests -n 2 --dist loadgroup --durations=15

lint: $(STAMP)
	$(VENV)/bin/ruff check jgrasp data_pipeline experiments tests
	$(VENV)/bin/ruff format --check jgrasp data_pipeline experiments tests
	$(VENV)/bin/lint-imports

data: $(STAMP)
	$(PY) -m jgrasp.app.cli data --config=experiments/$(EXP).py $(ARGS)

montage: $(STAMP)
	$(PY) -m jgrasp.app.cli montage --config=experiments/$(EXP).py $(ARGS)

export-yolo: $(STAMP)
	$(PY) -m jgrasp.app.cli export-yolo --config=experiments/$(EXP).py $(ARGS)

train: $(STAMP)
	$(PY) -m jgrasp.app.cli train --config=experiments/$(EXP).py $(ARGS)

eval: $(STAMP)
	$(PY) -m jgrasp.app.cli eval --config=experiments/$(EXP).py $(if $(CKPT),--ckpt $(CKPT)) $(ARGS)

export: $(STAMP)
	$(PY) -m jgrasp.app.cli export --config=experiments/$(EXP).py $(if $(CKPT),--ckpt $(CKPT)) $(ARGS)

predict: $(STAMP)
	$(PY) -m jgrasp.app.cli predict --config=experiments/$(EXP).py $(if $(CKPT),--ckpt $(CKPT)) \
		$(if $(ONNX),--onnx $(ONNX)) $(if $(INPUT),--input $(INPUT)) $(ARGS)

stream: $(STAMP)
	$(PY) -m jgrasp.app.cli stream --config=experiments/$(EXP).py --source $(SOURCE) $(if $(CKPT),--ckpt $(CKPT)) \
		$(if $(ONNX),--onnx $(ONNX)) $(ARGS)

system-report: $(STAMP)
	$(PY) -m jgrasp.app.cli system-report --config=experiments/$(EXP).py $(if $(CKPT),--ckpt $(CKPT)) \
		$(if $(ONNX),--onnx $(ONNX)) $(ARGS)

sweep: $(STAMP)
	$(PY) -m jgrasp.app.cli sweep --sweep $(SWEEP) $(ARGS)

model-info: $(STAMP)
	$(PY) -m jgrasp.app.cli model-info --config=experiments/$(EXP).py $(ARGS)

config: $(STAMP)
	$(PY) -m jgrasp.app.cli config --config=experiments/$(EXP).py $(ARGS)

bench-data: $(STAMP)
	$(PY) -m jgrasp.bench.data $(ARGS)

bench-train: $(STAMP)
	$(PY) -m jgrasp.bench.train $(ARGS)

bench-infer: $(STAMP)
	$(PY) -m jgrasp.bench.infer $(ARGS)

bench: $(STAMP)
	$(PY) -m jgrasp.bench.run_all $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
