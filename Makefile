# The two commands a newcomer runs: `make demo` and `make test`. Both set up first and are
# idempotent: the venv is rebuilt only when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo_out

.PHONY: setup demo test test-all bench clean syslibs browser

setup: $(STAMP) syslibs browser

# [splat]: torch for the splat trainer, pinned to the version whose CPU wheel is on the
# find-links path (an open range would pull PyPI's multi-GB CUDA build).
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[splat]'
	touch $(STAMP)

# open3d needs libusb-1.0 at import time; install it when we can, else say how.
syslibs:
	@if ! /sbin/ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing libusb-1.0-0 (open3d needs it)"; \
	    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)) \
	      || { echo "could not install libusb-1.0-0; run: sudo apt-get install -y libusb-1.0-0"; exit 1; }; \
	  else \
	    echo "open3d needs libusb-1.0; run: sudo apt-get install -y libusb-1.0-0"; exit 1; \
	  fi; \
	fi

# The viewer's browser test renders in headless Chromium (Debian's chromium package); install
# it when we can, else say how. Never fails: without it that test is skipped with the reason.
browser:
	@if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing chromium (the viewer's browser test needs it)"; \
	    (apt-get install -y -q chromium >/dev/null 2>&1 || (apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null)) \
	      || echo "could not install chromium; the browser test will be skipped (run: sudo apt-get install -y chromium)"; \
	  else \
	    echo "no chromium: the viewer's browser test will be skipped (run: sudo apt-get install -y chromium)"; \
	  fi; \
	fi

demo: setup
	$(PY) -m sim.demo --out $(DEMO_DIR)

test: setup
	$(PY) -m pytest -q

test-all: setup
	$(PY) -m pytest -q -m ""

bench: setup
	$(PY) bench/run_all.py

clean:
	rm -rf $(DEMO_DIR) .pytest_cache
