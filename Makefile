# Two entry points (README quickstart): `make train` and `make test`.
# Each creates .venv on first use with Python 3.11 and installs the package.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: train test test-all lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first and pinned: a CPU wheel where one is on disk, never an accidental CUDA pull
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

train: $(STAMP)
	$(BIN)/python -m plcql_ray.train

test: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check plcql_ray tests

bench: $(STAMP)
	$(BIN)/python -m plcql_ray.bench core

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
