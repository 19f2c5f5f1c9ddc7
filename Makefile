# Two commands do everything on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench mutants venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/jitfleet demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python -m tests.bench.run

# Mutation testing of the verifier, the cost masks, the ledger, the explanations and the round handling
# (tests/bench/bench_mutants.py); writes its section of tests/bench/README.md.
$(VENV)/.mutants: $(STAMP)
	$(BIN)/pip install --quiet -e '.[test,mutants]'
	touch $(VENV)/.mutants

mutants: $(VENV)/.mutants
	$(BIN)/python -m tests.bench.run mutants

clean:
	rm -rf $(VENV) build *.egg-info runs
