# The two entry points of the README: `make demo` and `make test`.
# Both install everything first (`make setup`, idempotent and quick when nothing changed).

PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-stamp
# open3d needs libusb; headless RenderEngineVtk needs EGL + Mesa; tcmalloc speeds up torch;
# the Meshcat HTML test opens the recording in headless Chromium.
APT_PACKAGES := libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri libtcmalloc-minimal4 \
  chromium-headless-shell
TCMALLOC := /usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup apt demo test lint bench diagrams clean

setup: apt $(STAMP)

apt:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing apt packages:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

demo: setup
	$(PY) -m n2m_drake.run_sequence --task pick_drop

test: setup
	$(PY) -m pytest -q tests

lint: setup
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

bench: setup
	LD_PRELOAD=$(TCMALLOC) $(PY) -m n2m_drake.bench --output artifacts/bench.json

# Regenerates diagrams/station.svg (needs graphviz's `dot`).
diagrams: setup
	@command -v dot >/dev/null || ($(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq graphviz)
	$(PY) -m n2m_drake.station --graphviz diagrams/station.svg --scenario_file diagrams/pick.yaml

clean:
	rm -rf $(VENV) build *.egg-info
