# mavquad: `make demo` flies the built-in SITL, `make test` runs lint and the test suite.
# Both create the virtual environment in .venv and install the package into it first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out

.PHONY: demo test experiments bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

demo: $(BIN)/.installed
	$(BIN)/mavquad experiment all --out $(OUT)

experiments: $(BIN)/.installed
	$(BIN)/mavquad experiment all --out $(OUT)

test: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

bench: $(BIN)/.installed
	$(BIN)/python tools/bench_mpc.py --json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache .hypothesis
