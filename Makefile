# Two commands do all the set-up on a fresh Debian machine with Python 3.11:
#   make quickstart   collect demos, train, evaluate, write a report
#   make test         the test suite (what CI runs)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
TORCH_VERSION ?= 2.13.0
EXTRAS ?= dev,adroit,onnx,openvino,int8,slurm,serve,edge,real,viz
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install system-deps test quickstart bench clean

# Debian libraries for headless MuJoCo rendering (EGL through Mesa) and a compiler for fpsample's sdist
# (videos use the ffmpeg binary that imageio-ffmpeg ships); chromium takes the web viewer's pictures in tests/viz.
system-deps:
	@if command -v apt-get >/dev/null 2>&1; then \
	  missing=""; \
	  for p in libegl1 libgl1-mesa-dri libopengl0 libegl-mesa0 g++ chromium; do \
	    dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; \
	  done; \
	  if [ -n "$$missing" ]; then \
	    echo "installing Debian packages:$$missing"; \
	    (apt-get update -qq || sudo apt-get update -qq) && \
	    (apt-get install -y -qq $$missing || sudo apt-get install -y -qq $$missing); \
	  fi; \
	fi

$(VENV)/.installed: pyproject.toml
	$(MAKE) system-deps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# torch first and pinned: an unpinned resolve would pull a multi-GB CUDA build
	$(PY) -c "import torch" 2>/dev/null || $(PIP) install -q torch==$(TORCH_VERSION)
	$(PIP) install -q -e ".[$(EXTRAS)]"
	touch $@

install: $(VENV)/.installed

# The import contracts of pyproject.toml ([tool.importlinter]: the package's layers) are checked first.
# A single-node SLURM runs for the sweep tests (scripts/slurm-local.sh, needs root; started here and stopped after,
# even when tests fail; one already running is left as it is). Where it cannot start they skip, except under CI.
test: install
	$(VENV)/bin/lint-imports --no-cache
	bash scripts/run-tests.sh $(PY)

quickstart: install
	$(VENV)/bin/mamba-policy quickstart

bench: install
	$(PY) benchmarks/efficiency.py

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info
