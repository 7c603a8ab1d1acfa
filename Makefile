# The two entry points of a fresh machine: `make demo` and `make test`.
# Both create the virtual environment (and install what it needs) if it is missing.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.t2h-installed

.PHONY: demo test bench venv clean docs

venv: $(STAMP)

# Debian packages the tests need, installed only when missing, as root: EGL/GL that franky-sim's MuJoCo
# may load headless; openssl for the WAN test's certificates.
FRANKY_SIM_DEBS := libegl1 libgl1 openssl

$(STAMP): pyproject.toml
	@missing=""; for p in $(FRANKY_SIM_DEBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing$$missing (Debian packages for the tests)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else echo "warning: missing Debian packages$$missing (franky-sim tests may fail): apt-get install$$missing"; fi; \
	fi
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,franky]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/t2h demo

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/t2h bench

docs: $(STAMP)
	$(BIN)/t2h keys   # the key table; docs/keys.md holds it (tests/test_schemas.py checks it is current)

clean:
	rm -rf $(VENV) out .pytest_cache
