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

# The tests marked `alone`, which load both cores themselves, run first, one by one, each
# module in a pytest of its own, the SITL's flood test first: run after the campaign's tests,
# after the helix flood and RotorPy's lockstep flight, or right after the two-worker suite
# below, it missed its rates (the flood's 10 000/s, then 70 % of TIMESYNC answered: 12, 18 and
# 20 of 30; quiet, 26 of 30) in five fresh-clone runs; first and quiet, CI once saw 20 of 30.
# The rest of the tests run two at a time (pytest-xdist: 7.4 min instead of 14.9 here at
# 259b211; today's 656 took 8.9 min in a fresh-clone CI run at a8ea041). Each module runs on
# one worker (loadfile), so its module fixtures (test_heading's flights) are built once.
# The autopilot SITL tests (pytest -m autopilot) run after the rest, on a quiet machine: they fly
# in real time against SITLs that run in real time, and flown beside the rest on two cores they
# were starved until the guard tripped. They run in two lanes at once, ArduPilot's in one and
# the two PX4 sessions (its flights, then the profile's checks on a PX4 boot of their own) one
# after the other in the other: at most one PX4 boot, one ArduPilot and two flights on the two
# cores (three sessions at once put two PX4 boots and three flights there). Each lane's demo is
# identified from (ArduPilot's flown with the default vehicle file). Not here:
# tests/test_identify_autopilots.py (the identified file's step, run by hand, `pytest -m
# autopilot` on it: about 2 min of flights an autopilot, in each lane, which would take make
# test past 15 min).
AUTOPILOT_LANES := ardupilot px4,px4_profile
ALONE_MODULES := sitl_hardening flood rotorpy campaign phase_lock
test: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	rest=0; for module in $(ALONE_MODULES); do \
	  $(BIN)/python -m pytest -q -m "alone and not autopilot" tests/test_$$module.py || rest=1; \
	done; \
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not autopilot and not alone" || rest=1; \
	rm -f .pytest-*.log; pids=""; for lane in $(AUTOPILOT_LANES); do \
	  ( failed=0; for module in $$(echo $$lane | tr , ' '); do \
	      $(BIN)/python -m pytest -q -m autopilot tests/test_$$module.py \
	        > .pytest-$$module.log 2>&1 || failed=1; \
	    done; exit $$failed ) & pids="$$pids $$!"; \
	done; \
	autopilot=0; for pid in $$pids; do wait $$pid || autopilot=1; done; \
	for module in $$(echo $(AUTOPILOT_LANES) | tr , ' '); do \
	  echo "--- the $$module SITL tests (pytest -m autopilot tests/test_$$module.py):"; \
	  cat .pytest-$$module.log; \
	done; \
	[ $$rest -eq 0 ] && [ $$autopilot -eq 0 ]

bench: $(BIN)/.installed
	$(BIN)/python tools/bench_mpc.py --json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache .hypothesis .pytest-*.log
