PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: install install-serve chromium wrk run test lint bench reproduce openapi clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Everything: service, training, development tools and the bench-only comparison.
$(VENV)/.installed-all: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e ".[train,dev,bench]"
	touch $@

# What serving needs (no torch, no OpenDSS).
$(VENV)/.installed-serve: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e .
	touch $@

install: $(VENV)/.installed-all chromium wrk

# The browser test and `dsse screenshot` drive Debian's Chromium (never a downloaded one).
chromium:
	@if [ ! -x /usr/bin/chromium ]; then \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get update && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y chromium; \
	fi

# `dsse bench --only http`, `load` and `soak` drive the server with wrk (Debian's package).
wrk:
	@if ! command -v wrk >/dev/null; then \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get update && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y wrk; \
	fi

install-serve: $(VENV)/.installed-serve

run: install-serve
	$(BIN)/dsse serve --models models --host $(HOST) --port $(PORT)

test: install
	$(BIN)/python -m pytest -q

lint: install
	$(BIN)/ruff check .

bench: install
	$(BIN)/dsse bench

reproduce: install
	$(BIN)/dsse reproduce

openapi: install
	$(BIN)/dsse openapi --out openapi.yaml

clean:
	rm -rf $(VENV) data .pytest_cache
