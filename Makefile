# One-command set-up: every target that needs the environment depends on the stamp.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DATA    ?= fixtures/captures/default
OUT     ?= runs/$(notdir $(patsubst %/,%,$(DATA)))
LLVM19  := /usr/lib/x86_64-linux-gnu/libLLVM.so.19.1
export DRJIT_LIBLLVM_PATH ?= $(LLVM19)

.PHONY: setup setup-fixtures setup-browser setup-gltf-validator setup-blender run test lint bench fixtures clean

setup: $(STAMP)

# open3d links libusb-1.0 at import time; install it from apt when it is missing.
$(STAMP): pyproject.toml
	@if [ "$$($(PY) -c 'import ctypes.util; print(ctypes.util.find_library("usb-1.0") or "")')" = "" ]; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || \
	  { $$SUDO apt-get update -q >/dev/null && $$SUDO apt-get install -y -q libusb-1.0-0 >/dev/null; }; \
	fi
	@[ -x $(BIN)/python ] || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

# Mitsuba's llvm variants need LLVM 19 (Debian's libllvm19).
$(VENV)/.fixtures: $(STAMP)
	@if [ ! -e $(LLVM19) ]; then \
	  SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y -q libllvm19 >/dev/null 2>&1 || \
	  { $$SUDO apt-get update -q >/dev/null && $$SUDO apt-get install -y -q libllvm19 >/dev/null; }; \
	fi
	$(BIN)/python -m pip install -q -e '.[dev,fixtures]'
	@touch $@

setup-fixtures: $(VENV)/.fixtures

# tests/test_report.py renders report.html in Debian's headless chromium; where it
# cannot be installed, that one test skips (and this is retried on the next make test).
$(VENV)/.browser: $(STAMP)
	@if ! command -v chromium >/dev/null 2>&1; then \
	  echo "installing chromium (the report's browser test)"; \
	  SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y -q chromium >/dev/null 2>&1 || \
	  { $$SUDO apt-get update -q >/dev/null 2>&1 && $$SUDO apt-get install -y -q chromium >/dev/null 2>&1; } || \
	  echo "chromium could not be installed: the browser test of report.html will skip"; \
	fi
	@if command -v chromium >/dev/null 2>&1; then touch $@; fi

setup-browser: $(VENV)/.browser

# tests/test_export.py checks the exported glTF with the Khronos glTF validator (npm); where
# npm is missing or the install fails, that one test skips (retried on the next make test).
GLTF_VALIDATOR := $(VENV)/gltf-validator
$(GLTF_VALIDATOR)/.installed: $(STAMP)
	@if command -v npm >/dev/null 2>&1; then \
	  npm install --silent --no-audit --no-fund --prefix $(GLTF_VALIDATOR) gltf-validator@2.0.0-dev.3.10 >/dev/null 2>&1 \
	    && touch $@ || echo "gltf-validator could not be installed: its test will skip"; \
	else echo "npm not found: the glTF validator test will skip"; fi

setup-gltf-validator: $(GLTF_VALIDATOR)/.installed

# Blender as a module (bpy) pins numpy < 2 and the project needs numpy >= 2, so it gets its own
# venv; tests/test_export.py's Blender test runs bench/blender_check.py with it (and skips
# without it). bpy wants the Python its Blender was built with (3.11 for Blender 4.x-5.0).
BLENDER_VENV := .venv-blender
$(BLENDER_VENV)/.installed:
	@[ -x $(BLENDER_VENV)/bin/python ] || $(PY) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/python -m pip install -q --upgrade pip
	$(BLENDER_VENV)/bin/python -m pip install -q bpy
	@touch $@

setup-blender: $(BLENDER_VENV)/.installed

run: $(STAMP)
	$(BIN)/python -m pipeline run $(DATA) --out $(OUT)

# The test files run on every core (pytest-xdist), each file's tests in one worker so that a
# module's shared fixture run is made once; a test's outcome does not depend on the worker.
test: $(STAMP) $(VENV)/.browser $(GLTF_VALIDATOR)/.installed
	$(BIN)/python -m ruff check .
	$(BIN)/python -m pytest -q --durations=15 -n auto --dist loadfile

lint: $(STAMP)
	$(BIN)/python -m ruff check .

# The whole bench takes about an hour on 2 cores; `make bench BENCH="--quick"` is a smoke run,
# `make bench BENCH="irradiance estimate"` runs named modules.
BENCH ?=
bench: $(VENV)/.fixtures
	$(BIN)/python -m bench $(BENCH)

fixtures: $(VENV)/.fixtures
	$(BIN)/python -m fixtures.generate

clean:
	rm -rf runs bench/results.json .pytest_cache
