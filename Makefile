# The two entry points of a fresh machine: `make demo` and `make test`.
# Both create the virtual environment (and install what it needs) if it is missing.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.t2h-installed

.PHONY: demo test bench venv clean docs

venv: $(STAMP)

$(STAMP): pyproject.toml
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
	$(BIN)/t2h keys > docs/keys-table.md

clean:
	rm -rf $(VENV) out .pytest_cache
