# Two entry points for a fresh machine (Python 3.11): `make run` and `make test`.
# The CPU build of torch is the default; GPU installs use the Docker image or TORCH_SPEC, e.g.
#   make run TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
PYTHON ?= python3
VENV ?= .venv
HOST ?= 127.0.0.1
PORT ?= 8000
TORCH_SPEC ?= torch==2.13.0
PYTEST_ARGS ?=
MUTATION_ARGS ?=
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: run test lint mutation install install-test system-deps clean

$(VENV)/.installed: pyproject.toml protocol/pyproject.toml clients/pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH_SPEC)
	$(PIP) install -q -c constraints.txt -e ./protocol -e ./clients -e '.[server,client]'
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed harness/pyproject.toml
	$(PIP) install -q -c constraints.txt -e ./protocol -e ./clients -e ./harness -e '.[server,client,test]'
	touch $@

install: $(VENV)/.installed

install-test: $(VENV)/.installed-test

## run the service on the embedded default model (http://$(HOST):$(PORT)/)
run: install
	$(VENV)/bin/silica serve --host $(HOST) --port $(PORT)

system-deps:
	bash scripts/install-system-deps.sh

## install everything the tests need (Python packages, Debian chromium and nginx) and run them all
test: install-test system-deps
	$(PY) -m pytest $(PYTEST_ARGS)

## the linter (ruff, configured in pyproject.toml), as .ci/run runs it
lint: install-test
	$(VENV)/bin/ruff check .

## mutation testing of the core maths, codecs, wire, scheduler, stream session and SDK (docs/testing.md;
## about 40 minutes on 2 cores, under nice; not part of CI): bench/results/mutation.json
mutation: install-test
	$(PIP) install -q -c constraints.txt -e ./protocol -e ./clients -e ./harness -e '.[server,client,test,mutation]'
	$(PY) scripts/mutation.py $(MUTATION_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
