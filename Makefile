# slam-service developer entry points. `make demo` and `make test` create or update .venv themselves
# from the lock (uv.lock, every direct and transitive dependency pinned with hashes) and are
# idempotent: the venv is synced again only when pyproject.toml or uv.lock change (stamp files).
# uv itself is bootstrapped into .uv/ with pip from tools/requirements-uv.txt (pinned, hashed).
# --compile-bytecode writes the .pyc files at install: where PYTHONDONTWRITEBYTECODE is set (this CI
# machine), every process (server, worker, observer, CLI) would otherwise compile its imports again.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
UV_HOME := .uv
UV := $(UV_HOME)/bin/uv
STAMP_RUN := $(VENV)/.stamp-run
STAMP_DEV := $(VENV)/.stamp-dev
# uv installs into .venv with the interpreter named by PYTHON; it never downloads a Python of its own.
export UV_PROJECT_ENVIRONMENT := $(VENV)
export UV_PYTHON := $(PYTHON)
export UV_PYTHON_DOWNLOADS := never

.PHONY: demo test lint bench lock clean-venv

$(UV): tools/requirements-uv.txt
	$(PYTHON) -m venv $(UV_HOME)
	$(UV_HOME)/bin/pip install --quiet --require-hashes -r tools/requirements-uv.txt
	touch $@

$(STAMP_RUN): pyproject.toml uv.lock | $(UV)
	$(UV) sync --frozen --quiet --compile-bytecode
	touch $@

$(STAMP_DEV): pyproject.toml uv.lock | $(UV)
	$(UV) sync --frozen --quiet --compile-bytecode --extra dev --extra eval
	touch $(STAMP_RUN) $@

demo: $(STAMP_RUN)
	$(PY) -m slam_service.demo --out out/demo

lint: $(STAMP_DEV)
	$(VENV)/bin/ruff check slam_service api tests benchmarks tools
	$(VENV)/bin/ruff format --check slam_service api tests benchmarks tools
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

test: lint
	$(VENV)/bin/pytest -q -p no:cacheprovider

bench: $(STAMP_DEV)
	$(PY) -m benchmarks.run_all

# Refresh the lock to the newest versions pyproject.toml allows (for every Python >= 3.11), and uv's pin.
lock: | $(UV)
	$(UV) lock --upgrade
	$(UV) pip compile tools/requirements-uv.in --generate-hashes --universal --no-header --quiet \
		-o tools/requirements-uv.txt

clean-venv:
	rm -rf $(VENV) $(UV_HOME)
