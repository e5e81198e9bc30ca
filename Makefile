# cos-grf: `make train` trains 3vs1 on the defaults, `make test` runs every check.
# Both install what is missing first (scripts/setup/setup.sh) and are quick when nothing is.
SHELL := /bin/bash
# .cargo/config.toml points every cargo command at the venv's libtorch and Python.
unexport LIBTORCH_USE_PYTORCH
CARGO ?= cargo
BIN := target/release/cos-grf

.PHONY: setup build test train bench-venv bench-cn ray-venv

setup:
	@bash scripts/setup/setup.sh

build: setup
	$(CARGO) build --release --locked

test: build ray-venv
	$(CARGO) fmt --check
	$(CARGO) clippy --release --all-targets --locked -- -D warnings
	# The unit tests one at a time: libtorch's random generator is process-wide, and seeded tests
	# must not share it with others. The integration tests start their runs in processes of their own.
	$(CARGO) test --release --locked --lib -- --test-threads=1
	$(CARGO) test --release --locked --test '*'

train: build
	$(BIN) train 3vs1

# Ray, for `sweep --ray` and its test, in a venv of its own (a cluster's nodes need it; cos-grf does not).
ray-venv:
	@bash scripts/setup/ray.sh

# The benchmark peers live in their own venv (several GB: a full PyTorch for VMAS).
bench-venv:
	@bash scripts/setup/bench.sh

bench-cn: build bench-venv
	$(BIN) bench cn --peers .venv-bench/bin/python --csv results/bench/cn-throughput.csv
