# One command surface for people and CI.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
APT_PACKAGES := libusb-1.0-0 libgl1 libgomp1 libsuitesparse-dev redis-server chromium

.PHONY: setup system-deps test test-slow test-all run bench lint fmt clean

setup: system-deps $(STAMP)

# System libraries: Open3D needs libusb/libGL/libgomp, scikit-sparse builds
# against SuiteSparse, the service needs redis-server, the viewer's browser test
# chromium. Installed only when missing.
system-deps:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing system packages:$$missing"; \
	    DEBIAN_FRONTEND=noninteractive apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else echo "missing system packages:$$missing (run as root or install them)"; exit 1; fi; \
	fi

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade "pip>=24,<27"
	$(BIN)/python -m pip install -q -e ".[dev]"
	@touch $(STAMP)

# `make test` leaves out the tests marked slow (the 100k accuracy, the service
# killed and restarted, the soak, the README walkthrough: more than half of the
# suite's time), to stay well under 15 minutes on 2 cores; CI (.ci/run) runs
# them too, with test-slow.  test-all: every test in one run.
test: setup
	$(BIN)/python -m pytest -q -m "not slow"

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

test-all: setup
	$(BIN)/python -m pytest -q

run: setup
	$(BIN)/python -m service.run

bench: setup
	$(BIN)/python bench/spectrum.py
	$(BIN)/python bench/accuracy.py

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

fmt: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
