# pairlab: the two commands a fresh Debian 12 machine needs are `make demo` and `make test`.
# Both run scripts/setup.sh first (idempotent: it only fetches what is missing).

CARGO ?= cargo
OUT ?= out

.PHONY: setup build demo test lint bench bench-render bench-serve bench-objects bench-data fixtures clean-deps

setup:
	@bash scripts/setup.sh

build: setup
	$(CARGO) build --release

## The main job: a ready labeling project for Pusher-v5 (pairs from the shipped BC policy,
## rendered), a labeler invite and an admin token printed, and the server running (Ctrl-C stops it).
demo: build
	@bash scripts/demo.sh

## Everything CI checks: formatting, lints, unit and integration tests (incl. Gymnasium replay).
test: setup lint
	$(CARGO) test --all-targets
	# The store's unit tests again, on the test PostgreSQL server (tests/it/pg.rs).
	PAIRLAB_TEST_STORE=postgres $(CARGO) test --lib store::

lint: setup
	$(CARGO) fmt --check
	$(CARGO) clippy --all-targets -- -D warnings

## Speed: env steps/s against raw mj_step and against Python Gymnasium (docs/perf.md).
bench: setup
	$(CARGO) run --release --bin bench_sim -- --seconds 1 --rounds 5

## Rendering and encoding speed against Gymnasium's own render loop (docs/perf.md; ~5 min).
bench-render: setup
	$(CARGO) run --release --bin bench_render

## Labeling-server load: 100 concurrent labelers on loopback against the real server (docs/perf.md).
## Trajectory storage: JSON lines against Parquet (bytes, throughput, DPO loading; docs/perf.md; ~10 min).
bench-data: setup
	$(CARGO) run --release --bin bench_data -- --dpo

bench-objects: setup
	bash scripts/bench_objects.sh

bench-serve: setup
	$(CARGO) build --release --bin pairlab --bin bench_serve
	./target/release/bench_serve

## Re-record the Gymnasium reference trajectories in tests/fixtures/gym (docs/formats.md).
fixtures: setup
	.deps/venv/bin/python scripts/gym_peer.py record --out tests/fixtures/gym
	.deps/venv/bin/python scripts/gym_peer.py frames --out tests/fixtures/gym/frames

clean-deps:
	rm -rf .deps
