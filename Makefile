# The two commands: `make demo` and `make test`. Both build .venv from scratch if needed, always with the
# pinned versions of constraints.txt (pyproject.toml holds ranges; an unconstrained torch is a CUDA build),
# pip and the build backend included (PIP_CONSTRAINT reaches pip's isolated build environment too).
# `make bench` adds the benchmarks' extra (stable-baselines3).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

PIP_INSTALL := PIP_CONSTRAINT=$(CURDIR)/constraints.txt $(BIN)/python -m pip install --quiet -c constraints.txt

.PHONY: demo test fuzz venv bench lint clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP_INSTALL) --upgrade pip
	$(PIP_INSTALL) -e ".[dev]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/fdrl run --preset demo --out runs/demo
	@echo "Report: runs/demo/report/index.html (and index.md)"

# The suite runs on every core (pytest-xdist, one worker per core; a test file stays on one worker, so its module
# fixtures run once; what that saves: docs/testing.md). `make test TEST_WORKERS=0` runs it in this process, one test
# after another.
TEST_WORKERS ?= auto

test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

# The generated hostile-input tests with many more cases than `make test` runs: FUZZ_EXAMPLES per property, and
# FUZZ_RUNS drawn values for the property that runs each accepted one through the whole pipeline at smoke size
# (one task, 100 RL steps; about a minute and a half each on a 2-core machine, so few)
FUZZ_EXAMPLES ?= 2000
FUZZ_RUNS ?= 30

fuzz: $(STAMP)
	FDRL_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) FDRL_FUZZ_RUNS=$(FUZZ_RUNS) $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile \
		tests/test_generated_config.py tests/test_generated_paths.py tests/test_generated_entry_points.py

bench: $(STAMP)
	$(PIP_INSTALL) -e ".[dev,bench]"

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) runs
