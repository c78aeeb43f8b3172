# The two set-up commands of the README: `make run` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PIP ?= $(BIN)/pip
HOST ?= 127.0.0.1
PORT ?= 8000
# torch comes first from this index, so that pip never picks the default index's Linux build,
# which pulls several GB of CUDA libraries. A GPU machine names a CUDA index instead, e.g.
# TORCH_INDEX=https://download.pytorch.org/whl/cu128; empty: keep whatever torch is installed
# (or let pip take it from the default index).
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
# The exact pin of pyproject.toml, so the two cannot disagree.
TORCH_REQ := $(shell sed -n 's/^ *"\(torch==[^"]*\)".*/\1/p' pyproject.toml)
# An unreachable index fails in under a second with no retries (DNS error) and after
# TORCH_INDEX_TIMEOUT_S when packets are dropped; a big download is not cut (a read timeout).
TORCH_INDEX_TIMEOUT_S ?= 15

.PHONY: install install-test torch run test lint browser-deps clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

## torch from TORCH_INDEX, else (unreachable, or no wheel there) from the default index.
torch: $(BIN)/python
	@if [ -n "$(TORCH_INDEX)" ]; then \
	  $(PIP) install --timeout $(TORCH_INDEX_TIMEOUT_S) --retries 0 --index-url "$(TORCH_INDEX)" "$(TORCH_REQ)" \
	  || { echo "$(TORCH_INDEX) failed: installing $(TORCH_REQ) from the default index instead" \
	            "(on Linux the CUDA build, several GB; set TORCH_INDEX to choose)" >&2; \
	       $(PIP) install "$(TORCH_REQ)"; }; \
	fi

install: torch
	$(PIP) install -e .

install-test: torch
	$(PIP) install -e '.[test]'

## Install, then run the API with an in-process ingestion worker (SQLite + local FAISS in ./data).
run: install
	$(BIN)/panoloc serve --host $(HOST) --port $(PORT) --with-worker

## Debian's Chromium + ChromeDriver for the browser tests (skipped where apt is unavailable).
browser-deps:
	@if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then \
	  if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null; \
	  else echo "chromium not installed and apt-get unavailable: browser tests will be skipped"; fi; \
	fi

## Install everything (package, test extras, Chromium), lint, and run the whole test suite.
test: install-test browser-deps
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

## The lint of `make test` alone (ruff, [tool.ruff] in pyproject.toml); installs nothing.
lint:
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
