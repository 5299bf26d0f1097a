# mavquad: `make demo` flies the built-in SITL over MAVLink, `make test` runs lint and the tests,
# `make experiments` reproduces the paper's experiments in process, `make bench` times the MPC.
# Each creates the virtual environment in .venv and installs the package into it first: what it
# runs needs: `make demo` and `make experiments` the package alone, `make test` and `make bench`
# the test extras (pytest, ruff, cvxpy, mavsdk, rotorpy) besides.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out

.PHONY: demo test experiments bench clean

$(BIN)/.installed-run: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e .
	touch $@

$(BIN)/.installed: $(BIN)/.installed-run
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

demo: $(BIN)/.installed-run
	$(BIN)/python tools/demo.py --out $(OUT)/demo

experiments: $(BIN)/.installed-run
	$(BIN)/mavquad experiment all --out $(OUT)

# The autopilot SITL tests (pytest -m autopilot) run after the rest, on a quiet machine: they fly
# in real time against SITLs that run in real time, and flown beside the rest on two cores they
# were starved until the guard tripped. ArduPilot, PX4 and the PX4 profile (its own PX4 boot)
# are independent: their three sessions run at once, each booting its SITL at collection.
AUTOPILOT_MODULES := ardupilot px4 px4_profile
test: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -m "not autopilot"; rest=$$?; \
	pids=""; for module in $(AUTOPILOT_MODULES); do \
	  $(BIN)/python -m pytest -q -m autopilot tests/test_$$module.py \
	    > .pytest-$$module.log 2>&1 & pids="$$pids $$!"; \
	done; \
	autopilot=0; for pid in $$pids; do wait $$pid || autopilot=1; done; \
	for module in $(AUTOPILOT_MODULES); do \
	  echo "--- the $$module SITL tests (pytest -m autopilot tests/test_$$module.py):"; \
	  cat .pytest-$$module.log; \
	done; \
	[ $$rest -eq 0 ] && [ $$autopilot -eq 0 ]

bench: $(BIN)/.installed
	$(BIN)/python tools/bench_mpc.py --json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache .hypothesis .pytest-*.log
