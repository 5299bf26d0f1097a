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

# The autopilot SITL flights (pytest -m autopilot) run after the rest, on a quiet machine: they
# fly in real time against SITLs that run in real time, and flown beside the rest on two cores
# they were starved until the guard tripped; their SITLs boot while the first of them runs.
test: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -m "not autopilot"; rest=$$?; \
	echo "--- the autopilot flights (pytest -m autopilot), after the rest:"; \
	$(BIN)/python -m pytest -q -m autopilot; autopilot=$$?; \
	[ $$rest -eq 0 ] && [ $$autopilot -eq 0 ]

bench: $(BIN)/.installed
	$(BIN)/python tools/bench_mpc.py --json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache .hypothesis
