# hilserve: `make demo` runs the main job on the embedded defaults, `make test` runs the tests.
# Both bootstrap everything they need: uv (into .tools/), the virtualenv (.venv/) and the
# locked dependencies (uv.lock). Python 3.12 comes from .python-version (pyenv or uv).

UV      := .tools/bin/uv
VENV    := .venv
BIN     := $(VENV)/bin
STEPS   ?= 30000
TASK    ?= lift
DEMOS   ?= data/demos/$(TASK)
RUN     ?= runs/$(TASK)-$(shell date +%Y%m%d-%H%M%S)

.PHONY: setup browser demo run train test lint format bench clean

$(UV):
	python3 -m venv .tools
	.tools/bin/pip install --quiet --disable-pip-version-check uv

# --compile-bytecode: every hilserve process (a job starts five) imports torch, robosuite
# and lerobot. Without .pyc files, and with PYTHONDONTWRITEBYTECODE set as on these
# machines, each import compiled them again: 4.1-4.2 s against 1.9 s to import the
# actor's modules (2026-12-16). The compile costs about 25 s once, at install.
$(VENV)/.synced: pyproject.toml uv.lock Makefile | $(UV)
	$(UV) sync --frozen --compile-bytecode
	touch $@

setup: $(VENV)/.synced

# The main job: start the service, record + import demos, submit a job (TASK=lift, stack or
# pick_place_can), watch it.
demo: setup
	$(BIN)/hilserve demo --task $(TASK) --steps $(STEPS) --demos-dir $(DEMOS)

# The same job without the service: `hilserve run` (router + processes) directly.
run: setup
	$(BIN)/hilserve demos record --task $(TASK) --episodes 20 --out $(DEMOS) --overwrite
	$(BIN)/hilserve run --task $(TASK) --demos $(DEMOS) --steps $(STEPS) --out $(RUN)

# The same learning in one process (the reference loop of the learning benchmark).
train: setup
	$(BIN)/hilserve demos record --task $(TASK) --episodes 20 --out $(DEMOS) --overwrite
	$(BIN)/hilserve train --task $(TASK) --demos $(DEMOS) --steps $(STEPS) --out $(RUN)

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# Debian's chromium for the browser teleop test (installed only when missing).
browser:
	@.ci/install-chromium

test: lint browser
	$(BIN)/pytest

bench: setup
	$(BIN)/python -m benchmarks.learner_speed
	$(BIN)/python -m benchmarks.buffer_speed

clean:
	rm -rf $(VENV) .tools
