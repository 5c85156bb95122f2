# meshswarm: `make test` and `make demo` set everything up on a fresh machine.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
DEMO_DIR ?= runs/demo

.PHONY: install system-deps test test-fast lint typecheck pytest demo bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# The network lab (tests/support/netlab.py) needs `ip`, `tc` and `nft`: as root, install Debian's
# iproute2 and nftables where one is missing (a no-op once they are there; without root the lab
# tests skip, saying why).
SBIN_PATH := $(PATH):/usr/sbin:/sbin
system-deps:
	@if [ "$$(id -u)" -eq 0 ] && ! PATH="$(SBIN_PATH)" sh -c 'command -v ip && command -v tc && command -v nft' >/dev/null 2>&1; then \
		DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends iproute2 nftables >/dev/null; \
	fi

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

typecheck: $(STAMP)
	$(VENV)/bin/mypy

pytest: $(STAMP) system-deps
	$(VENV)/bin/pytest

# Everything but the tests marked slow (processes, Zenoh sessions, long closed-loop runs).
test-fast: $(STAMP) system-deps
	$(VENV)/bin/pytest -m "not slow"

test: lint typecheck pytest

# Flies s1_n5 live: sitl-fleet + five swarm-agent processes at 3x (what this 2-core machine
# keeps up with), recorded, summarised and drawn.
demo: $(STAMP)
	$(VENV)/bin/swarm-gcs run configs/scenarios/s1_n5.toml --seed 0 --speedup 3 --out $(DEMO_DIR)
	$(VENV)/bin/swarm-gcs figures $(DEMO_DIR)
	$(VENV)/bin/rerun rrd verify $(DEMO_DIR)/run.rrd
	@echo "demo: summary $(DEMO_DIR)/summary.json, recording $(DEMO_DIR)/run.rrd, figures $(DEMO_DIR)/figures/"
	@echo "replay: $(VENV)/bin/rerun $(DEMO_DIR)/run.rrd"

bench: $(STAMP)
	$(PY) -m benchmarks.bench_mpc
	$(PY) -m benchmarks.bench_scenarios
	$(PY) -m benchmarks.bench_sitl
	$(PY) -m benchmarks.bench_agent --realtime-priority 10
	$(PY) -m benchmarks.bench_gcs --agent-rates
	$(PY) -m benchmarks.bench_live --case s1_n5:5 s2_n10:2

clean:
	rm -rf $(VENV) runs .mypy_cache .pytest_cache .ruff_cache
