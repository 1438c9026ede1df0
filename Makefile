# The two set-up commands of the README. Each creates .venv and installs what it needs,
# from nothing, idempotently (re-installing only when pyproject.toml changes).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
BASE := $(VENV)/.stigmarl-base
DEV := $(VENV)/.stigmarl-dev
RESULTS ?= results/paper

.PHONY: reproduce test browser lint bench clean

# the package and its runtime dependencies
$(BASE): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "stigmarl needs Python >= 3.11")'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(BASE)

# plus the test tools, the optional Ray backend (tested against a local Ray instance), the
# trainers extra (TorchRL, SuperSuit, Stable-Baselines3), the deep learners (stigmarl.deep)
# and TensorBoard (their curves).
# torch==2.13.0 goes in first, alone: pip takes it from the CPU build on disk, and then
# nothing that depends on torch pulls in another build (an open range would fetch a CUDA
# build of several GB)
$(DEV): $(BASE)
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev,ray,trainers,deep,tensorboard]'
	touch $(DEV)

## reproduce: the main job, the paper reproduction (SPEC §10) into $(RESULTS); run again (or
## after a crash), it reuses every finished job (--resume) and redoes only the rest
reproduce: $(BASE)
	$(BIN)/stigmarl reproduce --preset paper --out $(RESULTS) $(if $(wildcard $(RESULTS)/manifest.json),--resume,)

## browser: Debian's chromium and chromium-driver for the HTML viewer's browser test, installed
## with apt-get when missing (only as root with apt-get; never a browser download of its own)
browser:
	@if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then :; \
	elif command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
		echo "installing Debian chromium and chromium-driver (HTML viewer test)"; \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
			chromium chromium-driver >/dev/null; } \
			|| echo "warning: apt-get could not install chromium; the browser test will skip"; \
	else \
		echo "note: no /usr/bin/chromium and no root apt-get here; the browser test will skip"; \
	fi

## test: lint, the formatting check, numba's kernel cache filled once (tests/warm_kernels.py:
## two processes, each compiling half; seconds when warm) and the full test suite, on two
## worker processes (one file a worker at a time, so a module's fixtures are made once)
test: $(DEV) browser
	$(BIN)/ruff check src tests benchmarks docs examples
	$(BIN)/ruff format --check src tests benchmarks docs examples
	$(BIN)/python -m tests.warm_kernels
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

bench: $(DEV)
	$(BIN)/python benchmarks/bench_sim.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
