# demoscrub: `make demo` runs the main job on built-in data, `make test` the test suite.
# Both create the virtualenv and install everything on a fresh machine.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-min lint install bench bench-peers clean-venv

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# torch first, pinned: a bare `torch` requirement could otherwise pull a multi-GB CUDA build.
# Elsewhere, `make test TORCH_INDEX=https://download.pytorch.org/whl/cpu` takes PyTorch's CPU wheel.
TORCH_INDEX ?=
TORCH_FROM := $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX),)
# The review's browser tests drive Debian's chromium (Playwright downloads no browser here);
# without root and apt-get they skip and say why.
CHROMIUM := command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get \
	>/dev/null && apt-get update -q && apt-get install -y -q chromium; } || \
	echo "chromium not installed: the browser tests of demoscrub review skip"
$(STAMP): $(BIN)/python pyproject.toml
	@$(CHROMIUM)
	$(BIN)/pip install --quiet torch==2.13.0 $(TORCH_FROM)
	$(BIN)/pip install --quiet -e '.[dev,nao,pose,mocap,review,rerun,fast]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/demoscrub reproduce --out out/reproduce

# One torch thread per process: the tensors here are small, and on a shared machine two threads
# per process were measured 8-40x slower than one.
test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	OMP_NUM_THREADS=1 $(BIN)/pytest

# The oldest releases pyproject.toml admits, in a virtualenv of their own: .ci/min_requirements.py
# turns every `>=X` (core, dev, nao and pose) into `==X`, pip installs the package under those
# constraints, and the tests run, so a lower bound they fail with shows up here, not on a user's
# machine. The virtualenv is made afresh whenever pyproject.toml changes. MIN_PYTEST_ARGS leaves out
# tests marked `slow` (none are at present: the whole suite takes 2-5 minutes).
MIN_VENV := .venv-min
MIN_BIN := $(MIN_VENV)/bin
MIN_STAMP := $(MIN_VENV)/.installed
MIN_PYTEST_ARGS ?= -m "not slow"
$(MIN_STAMP): pyproject.toml .ci/min_requirements.py
	rm -rf $(MIN_VENV)
	@$(CHROMIUM)
	$(PYTHON) -m venv $(MIN_VENV)
	$(MIN_BIN)/pip install --quiet --upgrade pip
	$(MIN_BIN)/pip install --quiet torch==2.13.0 $(TORCH_FROM)
	$(MIN_BIN)/python .ci/min_requirements.py --extra dev --extra nao --extra pose --extra mocap \
		--extra review --extra rerun --extra fast > $(MIN_VENV)/constraints.txt
	$(MIN_BIN)/pip install --quiet -c $(MIN_VENV)/constraints.txt -e '.[dev,nao,pose,mocap,review,rerun,fast]'
	$(MIN_BIN)/pip check
	touch $(MIN_STAMP)

test-min: $(MIN_STAMP)
	$(MIN_BIN)/ruff check src tests benchmarks
	OMP_NUM_THREADS=1 $(MIN_BIN)/pytest $(MIN_PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/influence_scaling.py

clean-venv:
	rm -rf $(VENV)

# The peer libraries (pyDVL, Captum, Kronfluence, ...) live in their own virtualenv so their pins
# never reach the product's dependencies.
PEERS := .venv-peers
# The quick table by default; `make bench-peers PEERS_ARGS=--full` runs every method at 20x.
PEERS_ARGS ?=
bench-peers:
	test -x $(PEERS)/bin/python || $(PYTHON) -m venv $(PEERS)
	$(PEERS)/bin/pip install --quiet torch==2.13.0 $(TORCH_FROM)
	$(PEERS)/bin/pip install --quiet -e . -r benchmarks/requirements-peers.txt
	$(PEERS)/bin/python benchmarks/peers.py $(PEERS_ARGS)
