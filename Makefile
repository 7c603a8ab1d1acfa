# The two entry points of a fresh machine: `make demo` and `make test`.
# Each creates the virtual environment if it is missing and installs what it needs (only that):
# the demo the core services + plotting, the tests everything they exercise.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip --disable-pip-version-check
DEMO_STAMP := $(VENV)/.t2h-demo
TEST_STAMP := $(VENV)/.t2h-test
COMPOSE_STAMP := $(VENV)/.t2h-compose

.PHONY: demo test lint bench venv clean docs toxiproxy compose-config compose-up compose-down base-image

# Debian packages the tests need, installed only when missing, as root: EGL/GL that franky-sim's MuJoCo
# may load headless; openssl for the WAN test's certificates; iproute2 (ip netns) for the two-site tests;
# chromium for the console's and the WebXR page's browser tests; podman, runc, netavark + aardvark-dns + iptables
# (service names) and debootstrap (a base image without a registry) for the compose tests (tests/test_compose.py).
TEST_DEBS := libegl1 libgl1 openssl iproute2 chromium podman runc netavark aardvark-dns iptables debootstrap
# Go tools the tests need, installed with `go install` only when missing: Toxiproxy's server, the
# fault proxy between the two sites of tests/test_sites.py (binary `server` in $(go env GOPATH)/bin).
TOXIPROXY := github.com/Shopify/toxiproxy/v2/cmd/server@v2.11.0
# tests/composeconfig: `docker compose config` from compose-go, the library Docker Compose reads its
# files with (its Go modules from the module proxy), built into $(BIN); tests/test_deploy.py checks
# every stack with it where no Docker is.
COMPOSE_CONFIG := $(BIN)/compose-config

$(BIN)/python:
	@echo "[setup] creating $(VENV) (Python: $$($(PYTHON) --version 2>&1))"
	@$(PYTHON) -m venv $(VENV)

# pip's own progress, one line per package it fetches and per step, without its bookkeeping lines;
# the full output is kept in $(VENV)/pip-demo.log, and pip's exit status is make's.
PIP_LINES := sed -un -e 's/ (from [^)]*)$$//' -e '/^Collecting \|^  Downloading \|^  Using cached \|^Installing collected\|^Successfully installed\|ERROR\|error:/p'

$(DEMO_STAMP): pyproject.toml | $(BIN)/python
	@echo "[setup] installing T2H and what the demo needs (numpy, OpenCV, Zenoh, pydantic, matplotlib, mcap) into $(VENV):"
	@echo "[setup] about 420 MB, about a minute from a cold pip cache (once; later runs start at once)"
	@( $(PIP) install --progress-bar off -e '.[plot,record]' 2>&1; echo $$? > $(VENV)/.pip-status ) | tee $(VENV)/pip-demo.log | $(PIP_LINES)
	@test "$$(cat $(VENV)/.pip-status)" = 0 || { echo "[setup] pip failed; its output: $(VENV)/pip-demo.log"; exit 1; }
	@touch $@
	@echo "[setup] done: $$(du -sh $(VENV) | cut -f1) in $(VENV)"

$(TEST_STAMP): pyproject.toml Makefile | $(BIN)/python
	@missing=""; for p in $(TEST_DEBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "[setup] installing$$missing (Debian packages for the tests)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else echo "warning: missing Debian packages$$missing (franky-sim and console browser tests may fail): apt-get install$$missing"; fi; \
	fi
	@echo "[setup] installing T2H with the test, plotting, simulated-robot, console, recording, webxr and compose extras into $(VENV)"
	@$(PIP) install --progress-bar off -q -e '.[test,plot,sim-robot,console,record,webxr,compose]'
	@touch $@ $(DEMO_STAMP)

venv: $(TEST_STAMP)

demo: $(DEMO_STAMP)
	$(BIN)/t2h demo

lint: $(TEST_STAMP)
	$(BIN)/ruff check .

toxiproxy:
	@bin="$$(go env GOPATH 2>/dev/null)/bin/server"; \
	if ! "$$bin" -version 2>/dev/null | grep -q toxiproxy; then \
	  if command -v go >/dev/null; then echo "[setup] installing Toxiproxy v2.11.0 (go install $(TOXIPROXY))"; \
	    go install $(TOXIPROXY); \
	  else echo "warning: Go is missing: tests/test_sites.py needs Toxiproxy (go install $(TOXIPROXY))"; fi; \
	fi

$(COMPOSE_CONFIG): tests/composeconfig/main.go tests/composeconfig/go.mod tests/composeconfig/go.sum | $(BIN)/python
	@if command -v go >/dev/null; then echo "[setup] building tests/composeconfig (compose-go) into $(BIN)"; \
	  go -C tests/composeconfig build -buildvcs=false -o $(abspath $@) .; \
	else echo "warning: Go is missing: tests/test_deploy.py needs tests/composeconfig (go build)"; fi

compose-config: $(COMPOSE_CONFIG)

test: lint toxiproxy compose-config
	$(BIN)/python -m pytest

# ---- containers: the simulated stack (robot site + operator on this machine), deploy/compose.sh ----
# The engine is Docker Compose when a Docker daemon answers, else podman + podman-compose with
# deploy/containers.conf. The Quest bridge (QUEST_PORT, 10000) and the console (CONSOLE_PORT, 8090)
# are published on 127.0.0.1 (QUEST_HOST=0.0.0.0 / CONSOLE_HOST=... to change it).
# BUILD_CA: a CA bundle pip trusts while building the image (TLS-intercepting proxies; empty = pip's own).
BUILD_CA ?= $(wildcard /etc/ssl/certs/ca-certificates.crt)

$(COMPOSE_STAMP): pyproject.toml | $(BIN)/python
	@echo "[setup] installing T2H with t2h certs and podman-compose into $(VENV)"
	@$(PIP) install --progress-bar off -q -e '.[certs,compose]'
	@touch $@

deploy/certs/robot.password: | $(COMPOSE_STAMP)
	$(BIN)/t2h certs --out deploy/certs --robot-host localhost --robot-host "$$(hostname)"

compose-up: $(COMPOSE_STAMP) deploy/certs/robot.password
	BUILD_CA="$(BUILD_CA)" sh deploy/compose.sh up sim

compose-down:
	sh deploy/compose.sh down sim

base-image:
	sh deploy/base-image.sh "$$(sh deploy/compose.sh engine)" localhost/t2h-base:bookworm

bench: $(DEMO_STAMP)
	$(BIN)/t2h bench

docs: $(TEST_STAMP)
	$(BIN)/python -m tests.test_cli_docs --write   # the command outputs quoted in docs/ (tests/test_cli_docs.py checks them)
	$(BIN)/t2h keys   # the key table; docs/keys.md holds it (tests/test_schemas.py checks it is current)

clean:
	rm -rf $(VENV) out .pytest_cache
