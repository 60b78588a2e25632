# Two entry points for a fresh machine (Python 3.11): `make run` and `make test`.
# torch's CPU build is the default whatever pip's configuration (scripts/install-torch.sh: torch==2.13.0+cpu
# from PyTorch's CPU index, else from pip's own sources; the install fails if any nvidia-* package lands
# in the venv). A CUDA build is a choice: make run TORCH_VARIANT=cu128
# The service image: `make image` builds it with buildah (no Docker engine needed), `make image-check` runs it.
PYTHON ?= python3
VENV ?= .venv
VENV_ROS ?= .venv-ros
HOST ?= 127.0.0.1
PORT ?= 8000
TORCH_VARIANT ?= cpu
TORCH_VERSION ?= 2.13.0
IMAGE ?= localhost/silica:$(TORCH_VARIANT)
PYTEST_ARGS ?=
MUTATION_ARGS ?=
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

# TORCH_INDEX_URL (when given; empty = only pip's configured sources) goes to scripts/install-torch.sh
TORCH_ENV := TORCH_VARIANT=$(TORCH_VARIANT) TORCH_VERSION=$(TORCH_VERSION) \
  $(if $(filter undefined,$(origin TORCH_INDEX_URL)),,TORCH_INDEX_URL='$(TORCH_INDEX_URL)')
# the CPU install must hold no nvidia-* package, after torch and after everything else
NO_CUDA := $(if $(filter cpu,$(TORCH_VARIANT)),$(PY) scripts/check_no_cuda.py,true)

.PHONY: run test lint mutation install install-test install-ros2 system-deps image-deps image image-check clean

$(VENV)/.installed: pyproject.toml protocol/pyproject.toml clients/pyproject.toml constraints.txt scripts/install-torch.sh
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(TORCH_ENV) bash scripts/install-torch.sh $(PY)
	$(PIP) install -q -c constraints.txt -e ./protocol -e ./clients -e '.[server,client]'
	$(NO_CUDA)
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed harness/pyproject.toml
	$(PIP) install -q -c constraints.txt -e ./protocol -e ./clients -e ./harness -e '.[server,client,test]'
	$(NO_CUDA)
	touch $@

install: $(VENV)/.installed

install-test: $(VENV)/.installed-test

## ROS 2 (Kilted wheels from PyPI) for the rclpy node's tests, in a venv of its own (scripts/install-ros2.sh)
$(VENV_ROS)/.installed: pyproject.toml protocol/pyproject.toml clients/pyproject.toml constraints.txt \
  scripts/install-ros2.sh clients/ros2/setup.py
	bash scripts/install-ros2.sh $(VENV_ROS)
	touch $@

install-ros2: $(VENV_ROS)/.installed

## run the service on the embedded default model (http://$(HOST):$(PORT)/); the `silica` command is
## $(VENV)/bin/silica (or `source $(VENV)/bin/activate`)
run: install
	$(VENV)/bin/silica serve --host $(HOST) --port $(PORT)

system-deps:
	bash scripts/install-system-deps.sh

## install everything the tests need (Python packages, Debian chromium and nginx) and run them all
test: install-test install-ros2 system-deps
	$(PY) -m pytest $(PYTEST_ARGS)

## the linter (ruff, configured in pyproject.toml), as .ci/run runs it
lint: install-test
	$(VENV)/bin/ruff check .

## mutation testing of the core maths, codecs, wire, scheduler, stream session and SDK (docs/testing.md;
## about 40 minutes on 2 cores, under nice; not part of CI): bench/results/mutation.json
mutation: install-test
	$(PIP) install -q -c constraints.txt -e ./protocol -e ./clients -e ./harness -e '.[server,client,test,mutation]'
	$(PY) scripts/mutation.py $(MUTATION_ARGS)

## Debian buildah and mmdebstrap (the image is built and run without a Docker engine)
image-deps:
	bash scripts/install-system-deps.sh image

## build the service image from the Dockerfile with buildah on a local Debian base (docs/deployment.md)
image: image-deps
	IMAGE=$(IMAGE) TORCH_VARIANT=$(TORCH_VARIANT) bash scripts/build-image.sh

## run the image built by `make image` (buildah run) and check it from outside: config, /readyz, an RGB-D
## predict, the demo page, uid, size
image-check: install image-deps
	$(PY) scripts/check_image.py --image $(IMAGE) $(if $(IMAGE_REPORT),--report $(IMAGE_REPORT))

clean:
	rm -rf $(VENV) $(VENV_ROS) .pytest_cache
