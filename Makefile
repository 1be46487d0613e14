# Two entry points for a fresh machine: `make demo` and `make test`. Both set up what they need.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.deps-installed

.PHONY: setup build demo test test-fast test-rust test-python test-wheel lint docs bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# Every dependency and extra listed in pyproject.toml (torch is the large one), read from there
# so the list lives in one place; re-run only when pyproject changes.
DEPS = $(shell $(BIN)/python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
	print(' '.join(repr(d) for d in p['dependencies'] + sum(p['optional-dependencies'].values(), [])))")

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q maturin $(DEPS)
	touch $(STAMP)

# Builds the Rust extension (release) into the venv as an editable install.
build: $(STAMP)
	$(BIN)/maturin develop --release -q

setup: build

demo: setup
	$(BIN)/tempsample demo

test-rust:
	cargo test --workspace --release
	@if grep -qw avx512f /proc/cpuinfo && grep -qw avx512dq /proc/cpuinfo; then \
		cargo test --release -p tempsample-core --test sampler -- --ignored vector_kernels_match_scalar; \
	else \
		echo "SKIPPED vector_kernels_match_scalar: this CPU has no AVX-512 F/DQ, so there is no vector path to compare"; \
	fi

test-python: setup
	$(BIN)/python -m pytest -q

lint: setup
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --release -- -D warnings
	$(BIN)/ruff check python tests benchmarks examples
	$(BIN)/ruff format --check python tests benchmarks examples
	$(BIN)/python -m mypy.stubtest tempsample_rs._core --allowlist .stubtest-allowlist

# API reference (HTML under site/api) from the docstrings and the core's stub; a warning fails it.
API_MODULES = tempsample_rs tempsample_rs.torch tempsample_rs.store tempsample_rs.errors \
	tempsample_rs.extras tempsample_rs.remote tempsample_rs.planning tempsample_rs.reporting \
	tempsample_rs.mixtures tempsample_rs.stats tempsample_rs.policy tempsample_rs.ingest tempsample_rs.sim \
	tempsample_rs.assemble
docs: setup
	$(BIN)/python -W error -m pdoc --docformat google -o site/api $(API_MODULES)

# The suite again against the wheel maturin builds, installed into a clean venv.
test-wheel: setup
	bash .ci/test-wheel

test: setup test-rust test-python lint docs test-wheel

# The core crate's tests and every Python test that needs neither MuJoCo nor an experiment run.
test-fast: setup
	cargo test -p tempsample-core --release
	$(BIN)/python -m pytest -q -m "not sim"

bench: setup
	$(BIN)/python benchmarks/bench_sampler.py
	$(BIN)/python benchmarks/bench_torch.py

clean:
	cargo clean
	rm -rf $(VENV)
