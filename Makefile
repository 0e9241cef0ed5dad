# Two entry points for a newcomer on a fresh Debian machine (root, Python 3.11):
#   make demo   install what is missing, then run the main job on a small default
#   make test   install the same way, then run the test suite
# Everything else here is a helper of those two.

PYTHON      ?= python3
VENV        := .venv
PY          := $(VENV)/bin/python
PIP         := $(VENV)/bin/pip
MORE        := $(VENV)/bin/more
# The CPU wheel of torch that lies on disk on these machines; an unpinned torch
# would download a CUDA build of several GB.
TORCH_PIN   := torch==2.13.0
# Debian packages the Python wheels need: Open3D fails at import without libusb.
APT_PACKAGES := libusb-1.0-0 libgomp1
STAMP       := $(VENV)/.installed
DEMO_DIR    ?= runs/demo
PYTEST_ARGS ?=

.PHONY: demo test install system-deps lint clean-demo

demo: install
	$(PY) -m more.tools.demo --out $(DEMO_DIR)

test: install
	$(PY) -m more.tools.run_tests $(PYTEST_ARGS)

install: system-deps $(STAMP)

# apt-get only when a package is missing, so a second run costs nothing.
system-deps:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  if [ "$$(id -u)" = "0" ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH_PIN)
	$(PIP) install -q -e '.[dev]'
	@touch $(STAMP)

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy .

clean-demo:
	rm -rf $(DEMO_DIR)
