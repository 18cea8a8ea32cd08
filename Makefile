# The two commands a fresh clone needs: `make run` and `make test`. Both create .venv if missing.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-dev
SERVE_STAMP := $(VENV)/.installed-serve

.PHONY: run test lint bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check --upgrade pip
	$(BIN)/pip install -q --disable-pip-version-check -e '.[dev]'
	touch $@ $(SERVE_STAMP)

# the service needs only the serve extra (no torch); a dev venv already has it
$(SERVE_STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check --upgrade pip
	$(BIN)/pip install -q --disable-pip-version-check -e '.[serve]'
	touch $@

# The planning service on 127.0.0.1:8000 (models/default, every fetched town; settings: PLANNER_* env vars,
# see service/core/config.py; `planner serve` = uvicorn service.main:app with those settings). Try it: curl -s -X POST localhost:8000/plan -H 'Content-Type: application/json'
# --data @examples/plan_request.json
run: $(SERVE_STAMP)
	$(BIN)/planner maps fetch
	$(BIN)/planner serve --host 127.0.0.1 --port 8000

test: venv
	$(BIN)/planner maps fetch
	$(BIN)/python -m pytest -q

lint: venv
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: venv
	$(BIN)/planner maps fetch
	$(BIN)/python bench/router.py --out bench/results/router.json

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
