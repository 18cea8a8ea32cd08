# The two commands a fresh clone needs: `make run` and `make test`. Both create .venv if missing.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-dev

.PHONY: run test lint bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check --upgrade pip
	$(BIN)/pip install -q --disable-pip-version-check -e '.[dev]'
	touch $@

# Until the planning service exists, `make run` is the main job as far as it goes: fetch the real maps,
# route across Town03 (best route + alternatives) and render it to town03_route.png.
run: venv
	$(BIN)/planner maps fetch
	$(BIN)/planner route --map carla_Town03 --start=-76.3,-169.5,1.86 --goal 82.6,164.9 --alternatives 3
	$(BIN)/planner render-map --map carla_Town03 --out town03_route.png \
	    --route=-76.3,-169.5,1.86:82.6,164.9 --alternatives 3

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
