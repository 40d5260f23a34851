# Setup installs torch==2.13.0 (the CPU build) before anything that could pull another torch.
VENV ?= .venv
BIN := $(VENV)/bin
# Compiled modules kept (where the environment says not to write them): pytest's assertion rewriting
# of the test modules alone takes seconds a run, and every server process a test starts compiles ours.
# OpenMP's threads sleep while they wait rather than spin: a test's torch spinning on a core that
# another test process needs slowed some tests twentyfold (a 0.3 s training took 19 s).
PYTEST := PYTHONDONTWRITEBYTECODE= OMP_WAIT_POLICY=PASSIVE $(BIN)/python -m pytest

.PHONY: setup serve test test-fast lint results migration

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[research,dev,ray,ros]'
	touch $@

serve: setup
	$(BIN)/fastadapt serve

# The dashboard's browser tests need Debian's chromium (.ci/run installs it); the store tests a
# PostgreSQL server on 127.0.0.1:5432 (they skip without one, except in CI).
# A process per core, at most 4 (pytest-xdist), each module in one of them so that its servers start
# once: most of the suite waits on server processes, and another process uses the core meanwhile.
test: setup
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy
	$(PYTEST) -n auto --maxprocesses 4 --dist loadfile

# The edit-test loop: no server processes, no PostgreSQL, no browser (the tests marked `full`). In one
# process: a second would collect, import and load every session fixture again (seconds each).
test-fast: setup
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy
	$(PYTEST) -q -m "not full"

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# Every table and figure of docs/RESULTS.md from the run outputs committed under docs/ (no training).
results: setup
	$(BIN)/fastadapt results

# The next migration from the ORM's changes: make migration MESSAGE="add a column"
migration: setup
	$(BIN)/python -m service.store.migrate "$(MESSAGE)"
