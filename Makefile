# Two commands set everything up on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= runs/default
DEBS := iproute2 tmux openssl

.PHONY: setup run test test-faults lint bench docs clean system-deps

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	-@$(BIN)/rerun analytics disable >/dev/null 2>&1
	@touch $(STAMP)

# Debian packages used by the tests (multi-host namespaces, terminal tools, TLS test certificates); installed when missing.
system-deps:
	@missing=""; for p in $(DEBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else echo "missing Debian packages:$$missing (run as root or install them)"; fi; \
	fi

setup: $(STAMP) system-deps

run: setup
	$(BIN)/rig up --out $(OUT)

test: setup
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/pytest -q -m "not faults and not unsteady"

# The real-time fault campaign of docs/reliability.md (kill -9 each service, SIGSTOP, recorder kill, link cut).
test-faults: setup
	$(BIN)/pytest -q -m "faults or unsteady"

lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: setup
	$(BIN)/python bench/run_all.py

docs: setup
	$(BIN)/rig docs

clean:
	rm -rf runs .pytest_cache .ruff_cache
