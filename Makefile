# The two set-up commands of the README. Each creates .venv and installs what it needs,
# from nothing, idempotently (re-installing only when pyproject.toml changes).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stigmarl-installed

.PHONY: reproduce test lint bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "stigmarl needs Python >= 3.11")'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

## reproduce: the main job (until the experiment runner exists: one evaluation episode of
## every available method on the paper map, with its metrics)
reproduce: $(STAMP)
	$(BIN)/stigmarl run --method all --preset paper --seed 0

## test: lint and the full test suite
test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_sim.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
