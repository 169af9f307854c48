# Quickstart targets. Both create and reuse a local virtual environment in .venv.
# torch 2.13.0 is pinned on both paths; tools/torch_index.py says where it comes from. Without CUDA: from
# PyTorch's CPU wheel index (https://download.pytorch.org/whl/cpu) when it answers within 5 s, so no CUDA
# build is downloaded, else from the configured index (pip.conf / PIP_INDEX_URL: a mirror that offers
# 2.13.0+cpu, which sorts above 2.13.0, installs the CPU build too). TORCH_INDEX=URL names another index
# (make install TORCH_INDEX=https://download.pytorch.org/whl/cu126), TORCH_INDEX=configured skips the probe.
# Where nvidia-smi answers: the configured index's normal wheel (on PyPI the CUDA build) and the cuda extra
# (gsplat, which compiles its kernels with the CUDA toolkit's nvcc on first use, once, then loads the cache).
# The install ends by compiling the cpu rasteriser's numba kernels (structsplat/render/warmup.py, ~45 s on
# 2 cores, cached on disk), which the first reconstruct would otherwise pay.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
HAS_CUDA := $(shell nvidia-smi -L >/dev/null 2>&1 && echo 1)
comma := ,
TORCH := torch==2.13.0
TORCH_INDEX ?=
EXTRAS := $(if $(HAS_CUDA),dev$(comma)cuda,dev)
# make test runs the suite on this many pytest-xdist workers, one compute thread each (tests/conftest.py)
TEST_WORKERS ?= 2

.PHONY: install test demo lint bench clean-venv

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -q "$(TORCH)" $$(TORCH_INDEX="$(TORCH_INDEX)" $(PY) tools/torch_index.py $(if $(HAS_CUDA),--cuda))
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	$(PY) -m structsplat.render.warmup
	@if command -v npm >/dev/null 2>&1; then \
		npm install --silent --no-audit --no-fund --prefix tools/npm >/dev/null 2>&1 \
		|| echo "note: npm could not install @playcanvas/splat-transform; its PLY cross-check will fail"; \
	fi
	@touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

demo: $(STAMP)
	$(VENV)/bin/structsplat reconstruct examples/fox --out outputs/fox-demo --force

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) bench/ply_write.py

clean-venv:
	rm -rf $(VENV)
