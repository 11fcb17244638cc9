# rmjax: every target creates or refreshes the virtual environment it needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
EXPERIMENT ?= cpu
JOBS   ?= 2

.PHONY: venv venv-doom venv-gpu test test-slow sweep bench bench-quick lab clean

venv: $(STAMP)

# Reinstall when the pins or the package metadata change.
$(STAMP): requirements.lock pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip setuptools wheel
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

# The optional ViZDoom extra (pyproject's `doom`; about 10 s from a wheel): the doom-* tasks
# and their tests, skipped without it. `make test` (and test-slow, bench) install it first so
# that CI runs the Doom tests; `DOOM=0` leaves it out. `make sweep` never needs it.
DOOM ?= 1
DOOM_STAMP := $(VENV)/.installed-doom
venv-doom: $(DOOM_STAMP)

$(DOOM_STAMP): $(STAMP)
	$(PY) -m pip install -q vizdoom==1.3.2
	touch $(DOOM_STAMP)

ifeq ($(DOOM),1)
test test-slow bench bench-quick: $(DOOM_STAMP)
endif

# The CUDA 12 jaxlib plugin for an NVIDIA GPU (docs/gpu.md): `make venv GPU=1`, or GPU=1 on
# any target. Without GPU=1 nothing changes: the CPU install is the default.
GPU_STAMP := $(VENV)/.installed-gpu
venv-gpu: $(GPU_STAMP)

$(GPU_STAMP): $(STAMP) requirements-gpu.lock
	$(PY) -m pip install -q -r requirements-gpu.lock
	touch $(GPU_STAMP)

ifeq ($(GPU),1)
venv test test-slow sweep bench bench-quick: $(GPU_STAMP)
endif

test: $(STAMP)
	$(PY) -m pytest -n $(JOBS) --dist worksteal -q --durations=25

test-slow: $(STAMP)
	$(PY) -m pytest -n $(JOBS) --dist worksteal -q -m slow

sweep: $(STAMP)
	$(VENV)/bin/rmjax sweep experiments/$(EXPERIMENT).toml

# Results go to benchmarks/local/ (git-ignored); PUBLISH=1 writes the tracked figures
# (benchmarks/results/, docs/performance.md, the README's Performance section).
BENCH_FLAGS := $(if $(filter 1,$(PUBLISH)),--publish,)
bench: $(STAMP)
	$(PY) benchmarks/run_all.py $(BENCH_FLAGS)

bench-quick: $(STAMP)
	$(PY) benchmarks/run_all.py --quick $(BENCH_FLAGS)

# JupyterLab (pinned in requirements.lock) on notebooks/explore.ipynb.
lab: $(STAMP)
	$(VENV)/bin/jupyter lab notebooks/explore.ipynb

clean:
	rm -rf $(VENV) .pytest_cache .jax_cache
