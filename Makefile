# Two commands are all a new user needs: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup run test test-fast lint bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,cluster]'
	$(BIN)/wheelie warmup  # numba's cache: the first start after an install is then fast
	touch $(STAMP)

run: setup
	$(BIN)/wheelie serve

test: setup lint
	tools/ensure_chromium.sh
	$(BIN)/python -m pytest -q

# the unit tier (tests/conftest.py): no servers, subprocesses or browser, about a minute
test-fast: setup lint
	$(BIN)/python -m pytest -q -m unit

lint: setup  # mypy: controllers/ and server/ ([tool.mypy] in pyproject.toml)
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/mypy

bench: setup
	$(BIN)/wheelie bench

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
