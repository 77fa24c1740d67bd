# sprayswarm: `make demo` and `make test` set everything up on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
JOBS ?= auto
SITL_JOBS ?= 1
OUT ?= out

.PHONY: demo test explore bench venv bytecode clean mavproxy-test sitl-test fuzz soak

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[ground,test,bench,sweep]'
	touch $(STAMP)

# Bytecode for the project's own modules, before any run: an editable install compiles none
# (pip compiles only what it copies), and with PYTHONDONTWRITEBYTECODE set (this machine and its
# CI) every process would compile each module it imports again: about 0.1 s of CPU per
# process. Only what changed is compiled again.
bytecode: $(STAMP)
	@$(BIN)/python -m compileall -q -j 0 sprayswarm onboard ground_station sim_bridge benchmarks fuzz >/dev/null

demo: bytecode
	$(BIN)/python -m ground_station demo --out $(OUT)/demo

test: bytecode
	$(BIN)/python -m pytest -n $(JOBS) tests

# The property tests with fresh random examples (`make test` draws the same ones every run).
explore: bytecode
	HYPOTHESIS_PROFILE=explore $(BIN)/python -m pytest -n $(JOBS) -p no:cacheprovider \
		$$(grep -l '@given' tests/*.py)

# MAVProxy pulls in opencv, vtk and more (hundreds of MB), so its real-peer test has its own target.
mavproxy-test: bytecode
	$(BIN)/python -m pip install --quiet -e '.[mavproxy]'
	$(BIN)/python -m pytest tests/test_mock_tools.py -k mavproxy -rs

# Real ArduCopter and PX4 (SIH) SITL, built from source into ~/.cache/sprayswarm/sitl
# (tools/sitl/README.md), flown by the stack. The whole session runs in a network namespace with
# only loopback (SITL listens on every address). A test whose binary is missing is skipped.
# The last run's test directories (missions, run outputs, tlogs, agent and SITL logs) are kept
# in SITL_RUNS: the private /tmp of tools/sitl/isolated is gone when it exits. pytest empties
# the directory at the start of each run.
SITL_RUNS ?= $(HOME)/.cache/sprayswarm/sitl/last-run
sitl-test: bytecode
	SPRAYSWARM_SITL=1 tools/sitl/isolated $(BIN)/python -m pytest -p no:cacheprovider -n $(SITL_JOBS) \
		--basetemp=$(SITL_RUNS) tests/sitl -rs

bench: bytecode
	$(BIN)/python -m benchmarks

# structured fuzzing of a live mission: FUZZ_INPUTS per process type (a short run is in `make test`)
FUZZ_INPUTS ?= 100000
fuzz: bytecode
	$(BIN)/python -m fuzz --inputs $(FUZZ_INPUTS)

# a 16-UAV real-time mission for SOAK_S seconds, recording every process's RSS, CPU and message rates
SOAK_S ?= 3600
soak: bytecode
	$(BIN)/python -m benchmarks.soak --duration-s $(SOAK_S) --out $(OUT)/soak

clean:
	rm -rf $(VENV) $(OUT)
