# The README's two commands: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint type pytest pytest-all docs wheel-smoke bench format clean

$(STAMP): setup.cfg pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch first, pinned: an unpinned torch would pull a multi-GB CUDA build.
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	# The exact versions CI tests (setup.cfg has compatible ranges for users).
	$(PY) -m pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

# One scripted episode per world (seconds), then the whole GUIDER pipeline at the quick preset (minutes; resumable:
# rerun to continue, `guider reproduce --dry-run --preset quick --out results/quick` shows what is left).
demo: $(STAMP)
	$(VENV)/bin/guider demo --env maritime --out results/demo
	$(VENV)/bin/guider demo --env terrestrial --out results/demo
	$(VENV)/bin/guider reproduce --preset quick --env both --out results/quick

test: lint type pytest docs

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	# the layers of docs/layout.md (.importlinter): a package imports only the layers below it
	$(VENV)/bin/lint-imports --no-cache

type: $(STAMP)
	$(VENV)/bin/mypy sb3_guider envs

pytest: $(STAMP)
	$(PY) -m pytest -m "not slow" -n 2 --durations=10

pytest-all: $(STAMP)
	$(PY) -m pytest -n 2 --durations=10

# The documentation site (docs/, MyST pages and the autodoc API reference), warnings as errors; opens at
# docs/_build/html/index.html.
docs: $(STAMP)
	$(VENV)/bin/sphinx-build -W --keep-going -q -b html docs docs/_build/html

# A user's install: the wheel in a fresh venv, `guider demo` and a dry-run reproduce from outside the checkout (~1 min).
wheel-smoke: $(STAMP)
	bash .ci/wheel_smoke.sh $(PY)

bench: $(STAMP)
	$(PY) benchmarks/env_throughput.py

format: $(STAMP)
	$(VENV)/bin/ruff check --select I --fix .
	$(VENV)/bin/ruff format .

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache results
