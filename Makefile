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

# The autopilot SITL tests (pytest -m autopilot) boot their SITLs beside the rest (30-45 s of
# waiting), niced, then wait until the rest is done and .tests-running gone: they fly in real
# time against SITLs that run in real time, and starved by the rest they tripped the guard.
test: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	touch $(CURDIR)/.tests-running
	MAVQUAD_AUTOPILOT_FLIGHTS_AFTER=$(CURDIR)/.tests-running nice -n 10 \
	  $(BIN)/python -m pytest -q -m autopilot > .pytest-autopilot.log 2>&1 & flights=$$!; \
	$(BIN)/python -m pytest -q -m "not autopilot"; rest=$$?; rm -f $(CURDIR)/.tests-running; \
	wait $$flights; autopilot=$$?; \
	echo "--- the autopilot tests (pytest -m autopilot), flown after the rest:"; \
	cat .pytest-autopilot.log; \
	[ $$rest -eq 0 ] && [ $$autopilot -eq 0 ]

bench: $(BIN)/.installed
	$(BIN)/python tools/bench_mpc.py --json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache .hypothesis .pytest-autopilot.log .tests-running
