# Two entry points (README quickstart): `make train` and `make test`.
# Each creates .venv on first use with Python 3.11 and installs the package: torch's CPU
# build with pip (a wheel on this machine's disk where pip's find-links hold one, else from
# PyTorch's CPU index, TORCH_INDEX; never a multi-GB CUDA build by accident), the rest with
# uv from the package registry where it installs, plain pip otherwise (INSTALLER=pip).
# Both leave every installed module compiled to bytecode: where PYTHONDONTWRITEBYTECODE is
# set, Python writes none itself, and each process (every Ray worker of a run) would
# compile Ray, RLlib and torch's Python from source on import.
PYTHON    ?= python3.11
VENV      ?= .venv
INSTALLER ?= uv
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
BIN       := $(VENV)/bin
STAMP     := $(VENV)/.installed
SMAX      := $(VENV)/.installed-smax

.PHONY: train test test-fast test-all lint bench clean render-deps

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q --no-index --no-deps torch==2.13.0+cpu 2>/dev/null || \
	  $(BIN)/python -m pip install -q torch==2.13.0 --index-url $(TORCH_INDEX)
	@if [ "$(INSTALLER)" = uv ] && $(BIN)/python -m pip install -q uv 2>/dev/null; then \
	  echo "installing with uv"; $(BIN)/uv pip install -q --compile-bytecode --python $(BIN)/python -e '.[test]'; \
	else \
	  echo "installing with pip"; $(BIN)/python -m pip install -q -e '.[test]'; \
	fi
	touch $(STAMP)

# the optional extras (SMAX tasks: jaxmarl + CPU jax; OG-MARL vaults: flashbax): installed for
# the tests, not for `make train`
$(SMAX): $(STAMP)
	@if [ -x $(BIN)/uv ]; then $(BIN)/uv pip install -q --compile-bytecode --python $(BIN)/python -e '.[test,smax,og-marl]'; \
	else $(BIN)/python -m pip install -q -e '.[test,smax,og-marl]'; fi
	-@$(MAKE) --no-print-directory render-deps
	touch $(SMAX)

# headless MuJoCo frames (evaluate --render on MaMuJoCo tasks) go through EGL: Mesa's EGL
# and its software GL from the system's packages (Debian/Ubuntu), installed where missing
# (as root, or with sudo); MPE renders without it
render-deps:
	@if ldconfig -p | grep -q libEGL_mesa; then echo "Mesa EGL: present"; \
	else echo "installing Mesa EGL (libegl1 libegl-mesa0 libgl1-mesa-dri)"; \
	  $$([ "$$(id -u)" = 0 ] || echo sudo) apt-get install -y -q --no-install-recommends \
	    libegl1 libegl-mesa0 libgl1-mesa-dri; fi

# the package's own modules compiled first, for the same reason as the installed ones
train: $(STAMP)
	@$(BIN)/python -m compileall -q plcql_ray > /dev/null
	$(BIN)/python -m plcql_ray.train

# four pytest workers (pytest-xdist) on two cores, memory permitting: the tests run one
# torch thread each and most of a test's time is spent waiting on Ray, a subprocess or a
# start-up, so two workers leave the cores about half idle; idle workers take tests from
# busy ones (worksteal), which keeps the long tests spread among short ones (started
# together, they contend for the cores and take longer in all). Each worker starts Ray
# instances of its own: four workers where the machine has 16 GiB of memory or more, two
# below that. TEST_WORKERS=0 runs the tests in this process.
TEST_WORKERS ?= $(shell python3 -c "import os; print(4 if os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') >= 16 * 2**30 else 2)" 2>/dev/null || echo 2)
test: $(SMAX)
	@$(BIN)/python -m compileall -q plcql_ray tests > /dev/null
	$(BIN)/python -m pytest -m "not slow" -q --durations=25 -n $(TEST_WORKERS) --dist worksteal

# the edit loop: unit tests of core, data and envs, no Ray (well under a minute)
test-fast: $(STAMP)
	$(BIN)/python -m pytest tests/core tests/envs tests/data tests/test_layering.py -m "not slow and not ray" -q -p no:cacheprovider

test-all: $(SMAX)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check plcql_ray tests
	$(BIN)/ruff format --check plcql_ray tests

bench: $(STAMP)
	$(BIN)/python -m plcql_ray.bench core

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
