# The targets are exactly what CI and the README run. Every target first makes sure the
# cached Python environment exists (scripts/setup.sh: PyTorch 2.13.0 for libtorch, plus
# the interop packages); that is quick when it is already there.
SHELL := bash
CARGO ?= cargo
# Exports the environment tch-linked builds and the interop tests need.
ENV = venv="$$(scripts/setup.sh)" && export VIRTUAL_ENV="$$venv" PATH="$$venv/bin:$$PATH" \
      LIBTORCH_USE_PYTORCH=1 REACT_PYTHON="$$venv/bin/python"

.PHONY: all setup build test lint bench faults run reproduce clean

all: build

setup:
	@scripts/setup.sh >/dev/null

build:
	@$(ENV) && $(CARGO) build --workspace --bins

# The test suite: unit, integration and system tests (real processes on loopback).
# scripts/browser.sh installs Debian's chromium for the monitoring page's browser test.
test:
	@scripts/browser.sh
	@$(ENV) && $(CARGO) build --workspace --bins && $(CARGO) test --workspace

lint:
	$(CARGO) fmt --all --check
	@$(ENV) && $(CARGO) clippy --workspace --all-targets -- -D warnings

# Benchmarks print JSON lines.
bench:
	@$(ENV) && $(CARGO) build --release --workspace --bins && \
	  ./target/release/react bench bus && \
	  ./target/release/react-wake-sim bench && \
	  ./target/release/react-policy-server bench && \
	  ./target/release/react bench tunnel && \
	  ./target/release/react bench serve && \
	  ./target/release/react-logger bench && \
	  ./target/release/react-learner bench --preset small && \
	  ./target/release/react-rl-info

# The fault-injection suite with a 10-minute soak, judged as on the rig PC (README
# "Fault injection"); SOAK=3600 for the hour the issue asks of a release.
SOAK ?= 600
faults:
	@$(ENV) && $(CARGO) build --release --workspace --bins && \
	  mkdir -p runs && ./target/release/react faults --soak-seconds $(SOAK) --markdown runs/faults-table.md --trace runs/faults-soak-worst.jsonl

# The paper's experiments on the simulator, resumable (README "Reproducing the paper");
# BUDGET=smoke|1h|2h|full, results in results/REPRODUCTION.md.
BUDGET ?= 2h
reproduce:
	@$(ENV) && $(CARGO) build --release --workspace --bins && \
	  ./target/release/react reproduce --budget $(BUDGET)

# The main job: the simulated tunnel (see README).
run:
	@$(ENV) && $(CARGO) build --release --workspace --bins && \
	  ./target/release/react up deploy/sim.toml

clean:
	$(CARGO) clean
