# sprayswarm: `make demo` and `make test` set everything up on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
JOBS ?= auto
SITL_JOBS ?= 1
OUT ?= out

.PHONY: demo test bench venv clean mavproxy-test sitl-test fuzz soak

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[ground,test,bench,sweep]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m ground_station demo --out $(OUT)/demo

test: $(STAMP)
	$(BIN)/python -m pytest -n $(JOBS) tests

# MAVProxy pulls in opencv, vtk and more (hundreds of MB), so its real-peer test has its own target.
mavproxy-test: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[mavproxy]'
	$(BIN)/python -m pytest tests/test_mock_tools.py -k mavproxy -rs

# Real ArduCopter and PX4 (SIH) SITL, built from source into ~/.cache/sprayswarm/sitl
# (tools/sitl/README.md), flown by the stack. The whole session runs in a network namespace with
# only loopback (SITL listens on every address). A test whose binary is missing is skipped.
sitl-test: $(STAMP)
	SPRAYSWARM_SITL=1 tools/sitl/isolated $(BIN)/python -m pytest -p no:cacheprovider -n $(SITL_JOBS) tests/sitl -rs

bench: $(STAMP)
	$(BIN)/python -m benchmarks

# structured fuzzing of a live mission: FUZZ_INPUTS per process type (a short run is in `make test`)
FUZZ_INPUTS ?= 100000
fuzz: $(STAMP)
	$(BIN)/python -m fuzz --inputs $(FUZZ_INPUTS)

# a 16-UAV real-time mission for SOAK_S seconds, recording every process's RSS, CPU and message rates
SOAK_S ?= 3600
soak: $(STAMP)
	$(BIN)/python -m benchmarks.soak --duration-s $(SOAK_S) --out $(OUT)/soak

clean:
	rm -rf $(VENV) $(OUT)
