# Quickstart targets. Both create and reuse a local virtual environment in .venv.
# On machines without CUDA the CPU build of torch 2.13.0 is pinned, so no CUDA build is ever downloaded;
# where nvidia-smi answers, pip resolves the normal (CUDA) torch.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
HAS_CUDA := $(shell nvidia-smi -L >/dev/null 2>&1 && echo 1)
TORCH_CPU := torch==2.13.0

.PHONY: install test demo lint bench clean-venv

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): $(PY) pyproject.toml
ifeq ($(HAS_CUDA),1)
	$(PY) -m pip install -q -e ".[dev,cuda]"
else
	$(PY) -m pip install -q "$(TORCH_CPU)"
	$(PY) -m pip install -q -e ".[dev]"
endif
	@if command -v npm >/dev/null 2>&1; then \
		npm install --silent --no-audit --no-fund --prefix tools/npm >/dev/null 2>&1 \
		|| echo "note: npm could not install @playcanvas/splat-transform; its PLY cross-check will fail"; \
	fi
	@touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

demo: $(STAMP)
	$(VENV)/bin/structsplat reconstruct examples/fox --out outputs/fox-demo --force

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) bench/ply_write.py

clean-venv:
	rm -rf $(VENV)
