# The two commands: `make serve` and `make test`. Both set up .venv from pyproject.toml when needed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: serve test lint setup clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# system libraries: libusb-1.0 (pyrealsense2 loads it: the D415 driver and its tests)
LIBS := $(VENV)/.libs
$(LIBS): $(STAMP)
	ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || { apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libusb-1.0-0; }
	touch $(LIBS)

# system packages the tests need: Debian's chromium for the console's browser tests
SYSDEPS := $(VENV)/.sysdeps
$(SYSDEPS): $(LIBS)
	command -v chromium >/dev/null 2>&1 || { apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium; } || \
		echo "WARNING: Debian's chromium could not be installed: the browser tests will be skipped"
	command -v chromium >/dev/null 2>&1 && touch $(SYSDEPS) || true

serve: $(STAMP) $(LIBS)
	$(BIN)/octbot serve $(ARGS)

test: $(STAMP) $(SYSDEPS)
	$(BIN)/ruff check src tests
	$(BIN)/lint-imports  # the layering of ARCHITECTURE.md ([tool.importlinter] in pyproject.toml)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/ruff format --check src tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
