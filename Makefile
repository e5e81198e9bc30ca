# cos-grf: `make train` trains 3vs1 on the defaults, `make test` runs every check.
# Both install what is missing first (scripts/setup.sh) and are quick when nothing is.
SHELL := /bin/bash
VENV := $(CURDIR)/.venv
# The build links the venv's libtorch (tch) and Python (pyo3); the binary then needs neither
# variable at run time (rpaths and the venv path are baked in by build.rs).
export LIBTORCH := $(VENV)/lib/python3.11/site-packages/torch
export PYO3_PYTHON := $(VENV)/bin/python
unexport LIBTORCH_USE_PYTORCH
CARGO ?= cargo
BIN := target/release/cos-grf

.PHONY: setup build test train bench-venv bench-cn

setup:
	@bash scripts/setup.sh

build: setup
	$(CARGO) build --release --locked

test: build
	$(CARGO) fmt --check
	$(CARGO) clippy --release --all-targets --locked -- -D warnings
	$(CARGO) test --release --locked

train: build
	$(BIN) train 3vs1

# The benchmark peers live in their own venv (several GB: a full PyTorch for VMAS).
bench-venv:
	@bash scripts/setup-bench.sh

bench-cn: build bench-venv
	$(BIN) bench cn --peers .venv-bench/bin/python --csv results/bench/cn-throughput.csv
