# marmctl — the two commands of the quick start are `make demo` and `make test`.
# Every target creates .venv and installs what it needs when it is missing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install bytecode demo test test-fast lint bench fuzz clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	@touch $(STAMP)

install: $(STAMP)

# The project's bytecode, compiled once: with PYTHONDONTWRITEBYTECODE set (as on these
# VMs) every process the tests start (servers, their realtime halves, CLI runs) compiled
# every module again, about 0.25 s each (compileall only redoes what changed).
bytecode: $(STAMP)
	@$(PY) -m compileall -q marmctl slave_emulators bench tests > /dev/null

demo: $(STAMP) bytecode
	$(PY) -m marmctl.demo

FAST := -m "not e2e and not gui and not realtime"
SHARED := -m "not realtime"
TIMING := -m "realtime"
# the files and tests of the realtime table in tests/conftest.py: the timing run collects
# only them (2 s instead of 14 s for the whole suite)
TIMING_TESTS = $(shell $(PY) -c "import runpy; \
	print(' '.join(runpy.run_path('tests/conftest.py')['REALTIME_TESTS']))")

# Lint, every test whose verdict does not rest on timing on both cores (robots included),
# then the timing tests one at a time (they never share the machine with each other).
test: $(STAMP) bytecode lint
	MARM_TEST_TIER=shared $(PY) -m pytest -q -n 2 --durations=10 $(SHARED)
	$(PY) -m pytest -q --durations=15 $(TIMING) $(TIMING_TESTS)

# The tests that start no process and bring up no robot (see tests/conftest.py).
test-fast: $(STAMP) bytecode
	MARM_TEST_TIER=fast $(PY) -m pytest -q -n 2 $(FAST)

lint: $(STAMP)
	$(VENV)/bin/ruff check marmctl slave_emulators tests bench
	$(VENV)/bin/mypy

bench: $(STAMP)
	@mkdir -p .bench
	$(PY) -m bench

# A long fuzz run of the codec and a running server (>= 100 000 hostile datagrams).
fuzz: $(STAMP)
	MARM_FUZZ_EXAMPLES=2000 $(PY) -m pytest -q -p no:cacheprovider tests/protocol/test_fuzz.py
	$(PY) fuzz/fuzz_server.py --target session server -n 100000 --attack-each 10000

clean:
	rm -rf $(VENV) .bench .pytest_cache .mypy_cache .ruff_cache build *.egg-info
