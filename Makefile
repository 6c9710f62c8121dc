# slam-service developer entry points. `make demo` and `make test` create or update .venv themselves
# and are idempotent: the venv is rebuilt only when pyproject.toml changes (stamp files).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP_RUN := $(VENV)/.stamp-run
STAMP_DEV := $(VENV)/.stamp-dev

.PHONY: demo test lint bench clean-venv

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP_RUN): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e .
	touch $@

$(STAMP_DEV): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e '.[dev,eval]'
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

clean-venv:
	rm -rf $(VENV)
