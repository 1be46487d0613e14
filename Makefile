# Two entry points for a fresh machine: `make demo` and `make test`. Both set up what they need.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.deps-installed

.PHONY: setup build demo test test-rust test-python lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# Third-party dependencies (torch is the large one); re-run only when pyproject changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q maturin "numpy>=1.23" "tqdm>=4.60" "torch>=2.1" "torchdata>=0.8" \
		"mujoco==4.0.1" "gymnasium-robotics>=1.2" "mcap>=1.1" "mcap-ros2-support>=0.5" \
		"pytest>=7" "hypothesis>=6" "ruff>=0.5" "mypy>=1.8" "matplotlib>=3.7" "pyarrow>=14"
	touch $(STAMP)

# Builds the Rust extension (release) into the venv as an editable install.
build: $(STAMP)
	$(BIN)/maturin develop --release -q

setup: build

demo: setup
	$(BIN)/tempsample demo

test-rust:
	cargo test --workspace --release

test-python: setup
	$(BIN)/python -m pytest -q

lint: setup
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --release -- -D warnings
	$(BIN)/ruff check python tests benchmarks examples
	$(BIN)/ruff format --check python tests benchmarks examples
	$(BIN)/python -m mypy.stubtest tempsample_rs._core --allowlist .stubtest-allowlist

test: setup test-rust test-python lint

bench: setup
	$(BIN)/python benchmarks/bench_sampler.py
	$(BIN)/python benchmarks/bench_torch.py

clean:
	cargo clean
	rm -rf $(VENV)
