# jgrasp: every target bootstraps its own virtual environment on first use.
#   make train EXP=quickstart     make the data if missing, train, evaluate
#   make test                     the whole test suite (CPU, tiny configs)
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
NATIVE := $(VENV)/lib/jgrasp/libjgrasp_native.so
ENV := $(STAMP) $(NATIVE)
EXP ?= quickstart
ARGS ?=
CKPT ?=
SWEEP ?=
ONNX ?=
INPUT ?=
SOURCE ?= synthetic

# XLA's per-step buffers on transparent huge pages: glibc reads this when a process starts, so
# every target's processes inherit it (jgrasp/runtime/huge_pages.py, README § Train step). A
# setting of the user's own for glibc.malloc.hugetlb wins; other tunables are kept, also where
# given on make's command line (hence override).
override export GLIBC_TUNABLES := $(if $(findstring glibc.malloc.hugetlb=,$(GLIBC_TUNABLES)),$(GLIBC_TUNABLES),$(if $(GLIBC_TUNABLES),$(GLIBC_TUNABLES):)glibc.malloc.hugetlb=1)

.PHONY: venv test lint data montage export-yolo train eval sweep bench bench-data bench-train bench-profile bench-convs bench-torch bench-feed model-info clean \
	export predict bench-infer stream system-report config

venv: $(ENV)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

# The native kernels (oneDNN convolutions; fused GroupNorm and Eq. 11: config.model.conv_impl,
# norm_impl): compiled into the environment, rebuilt when a source changes. A failed build is
# reported and leaves "auto" on XLA.
$(NATIVE): $(STAMP) $(wildcard jgrasp/ops/native/*.cc jgrasp/ops/native/*.h) jgrasp/ops/native/build.py
	$(PY) -m jgrasp.ops.native.build || echo "jgrasp: continuing on XLA's kernels (no native build)"

test: $(ENV)
	$(PY) -m pytest tests -n 2 --dist loadgroup --durations=15

lint: $(ENV)
	$(VENV)/bin/ruff check jgrasp data_pipeline experiments tests
	$(VENV)/bin/ruff format --check jgrasp data_pipeline experiments tests
	$(VENV)/bin/lint-imports

data: $(ENV)
	$(PY) -m jgrasp.app.cli data --config=experiments/$(EXP).py $(ARGS)

montage: $(ENV)
	$(PY) -m jgrasp.app.cli montage --config=experiments/$(EXP).py $(ARGS)

export-yolo: $(ENV)
	$(PY) -m jgrasp.app.cli export-yolo --config=experiments/$(EXP).py $(ARGS)

train: $(ENV)
	$(PY) -m jgrasp.app.cli train --config=experiments/$(EXP).py $(ARGS)

eval: $(ENV)
	$(PY) -m jgrasp.app.cli eval --config=experiments/$(EXP).py $(if $(CKPT),--ckpt $(CKPT)) $(ARGS)

export: $(ENV)
	$(PY) -m jgrasp.app.cli export --config=experiments/$(EXP).py $(if $(CKPT),--ckpt $(CKPT)) $(ARGS)

predict: $(ENV)
	$(PY) -m jgrasp.app.cli predict --config=experiments/$(EXP).py $(if $(CKPT),--ckpt $(CKPT)) \
		$(if $(ONNX),--onnx $(ONNX)) $(if $(INPUT),--input $(INPUT)) $(ARGS)

stream: $(ENV)
	$(PY) -m jgrasp.app.cli stream --config=experiments/$(EXP).py --source $(SOURCE) $(if $(CKPT),--ckpt $(CKPT)) \
		$(if $(ONNX),--onnx $(ONNX)) $(ARGS)

system-report: $(ENV)
	$(PY) -m jgrasp.app.cli system-report --config=experiments/$(EXP).py $(if $(CKPT),--ckpt $(CKPT)) \
		$(if $(ONNX),--onnx $(ONNX)) $(ARGS)

sweep: $(ENV)
	$(PY) -m jgrasp.app.cli sweep --sweep $(SWEEP) $(ARGS)

model-info: $(ENV)
	$(PY) -m jgrasp.app.cli model-info --config=experiments/$(EXP).py $(ARGS)

config: $(ENV)
	$(PY) -m jgrasp.app.cli config --config=experiments/$(EXP).py $(ARGS)

bench-data: $(ENV)
	$(PY) -m jgrasp.bench.data $(ARGS)

bench-train: $(ENV)
	$(PY) -m jgrasp.bench.train $(ARGS)

bench-infer: $(ENV)
	$(PY) -m jgrasp.bench.infer $(ARGS)

bench-profile: $(ENV)
	$(PY) -m jgrasp.bench.profile $(ARGS)

# Each convolution of the network timed alone, per direction (jgrasp/bench/conv_layers.py).
bench-convs: $(ENV)
	$(PY) -m jgrasp.bench.conv_layers $(ARGS)

# What the input pipeline costs the experiment's train step (needs its data: make data EXP=...).
bench-feed: $(ENV)
	$(PY) -m jgrasp.bench.feed --config=experiments/$(EXP).py $(ARGS)

# The PyTorch twin needs torch (the `bench` extra, a CPU build from this machine's disk).
bench-torch: $(ENV)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q -e ".[bench]"
	$(PY) -m jgrasp.bench.torch_step $(ARGS)

bench: $(ENV)
	$(PY) -m jgrasp.bench.run_all $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
