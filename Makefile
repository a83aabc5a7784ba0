# treeon: the two commands are `make demo` and `make test` (see README.md).
# Both install what they need (Debian 12, as root or with sudo) and are safe to rerun.

SHELL := /bin/bash
APT_RUNTIME := build-essential pkg-config libgdal-dev libproj-dev libclang-dev clang gdal-bin proj-bin mesa-vulkan-drivers fonts-dejavu-core ca-certificates
# brotli: the end-to-end tests decode the server's br bodies with it.
APT_TEST := python3 python3-venv brotli
# The shared-cache end-to-end test starts a throwaway PostgreSQL on loopback.
APT_PG := postgresql
# Only when no npm is on PATH (a Node.js from elsewhere brings its own npm).
APT_NODE := nodejs npm
# The map viewer's end-to-end test drives a headless Chromium (WebGL through SwiftShader).
APT_BROWSER := chromium
VENV := .venv
PY := $(VENV)/bin/python
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
LISTEN ?= 127.0.0.1:8080
DATA_DIR ?= treeon-data
# Real datasets for the tests that use them (CI sets the same). Without them (no
# ../shared/data/real, e.g. a clone of your own) nothing is exported and those checks skip.
TREEON_REAL_DATA ?= $(wildcard $(abspath ../shared/data/real))
ifneq ($(strip $(TREEON_REAL_DATA)),)
export TREEON_REAL_DATA
else
unexport TREEON_REAL_DATA
endif

.PHONY: demo test deps deps-test build-release lint bench-synth bench-segmentation bench-model bench-formats bench-serve bench-cold bench-scale real-epochs real-survey

## Builds the release binary and the map viewer, and serves the embedded demo region:
## open the URL it prints (the map viewer at /).
demo: deps viewer build-release
	@echo "treeon demo: the map viewer opens at http://$(LISTEN)/ once the server is up"
	./target/release/treeon serve --listen $(LISTEN) --data-dir $(DATA_DIR) --viewer-dir viewer/dist --model model/weights/local

## Runs every test: Rust unit and integration tests, then the end-to-end suite.
test: deps deps-test viewer
	cargo build --workspace --all-targets --locked
	cargo test --workspace --locked
	TREEON_BIN=$(CURDIR)/target/debug/treeon TREEON_TRAIN_BIN=$(CURDIR)/target/debug/treeon-train $(PY) -m pytest -q tests/e2e

build-release:
	cargo build --release --locked -p treeon-server -p treeon-trainer

## System packages (only the missing ones trigger apt).
deps:
	@missing=""; for p in $(APT_RUNTIME); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $$missing; \
	fi
	@command -v cargo >/dev/null || { echo "cargo not found: install Rust (rustup) first"; exit 1; }

## The Python readers the end-to-end tests check outputs with, in a virtualenv, and the
## npm checkers (the Khronos glTF validator) in tests/node_modules, from tests/package-lock.json.
deps-test:
	@dpkg -s $(APT_TEST) >/dev/null 2>&1 || { $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $(APT_TEST); }
	@dpkg -s $(APT_PG) >/dev/null 2>&1 || { $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $(APT_PG); }
	@[ -x $(PY) ] || python3 -m venv $(VENV)
	@$(PY) -m pip install -q --disable-pip-version-check -r tests/requirements.txt
	@dpkg -s $(APT_BROWSER) >/dev/null 2>&1 || { $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $(APT_BROWSER); }
	@$(MAKE) --no-print-directory deps-node
	@[ tests/node_modules/.package-lock.json -nt tests/package-lock.json ] || npm ci --prefix tests --no-audit --no-fund --loglevel=error

.PHONY: deps-node viewer

## Node.js and npm (Debian's when none is on PATH).
deps-node:
	@command -v npm >/dev/null 2>&1 || { $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $(APT_NODE); }

## The map viewer served at / (docs/viewer.md): CesiumJS from npm (viewer/package-lock.json,
## one `npm ci`) and the page, built into viewer/dist; rebuilt only when its inputs change.
viewer: viewer/dist/build.json
viewer/dist/build.json: viewer/package-lock.json viewer/build.mjs $(wildcard viewer/src/*)
	@$(MAKE) --no-print-directory deps-node
	@[ viewer/node_modules/.package-lock.json -nt viewer/package-lock.json ] || npm ci --prefix viewer --no-audit --no-fund --loglevel=error
	node viewer/build.mjs

## Formatting and lints (run before committing).
lint:
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --locked -- -D warnings

## Synthetic training-set throughput (docs/benchmarks.md): TREES samples into target/bench-synth.
TREES ?= 3000
bench-synth: deps
	cargo build --release --locked -p treeon-trainer
	rm -rf target/bench-synth
	./target/release/treeon-train synth --trees $(TREES) --seed 1 --out target/bench-synth

## Tree detection accuracy and speed (docs/segmentation.md, docs/benchmarks.md).
bench-segmentation: deps
	cargo build --release --locked -p treeon-server
	TREEON_LOG=warn ./target/release/treeon segmentation-eval --regions 3 --work target/segmentation-eval

## The network's latency per tree, trees/s, FLOPs, matmul fraction and peak memory
## (docs/benchmarks.md): both configurations on the CPU; wgpu here is Mesa lavapipe.
bench-model: deps
	cargo build --release --locked -p treeon-server
	./target/release/treeon bench model --presets small,paper --backends cpu --batches 1,16 --runs 3
	./target/release/treeon bench model --presets small --backends wgpu --batches 1 --runs 1

## Bytes per tree and per point, and encoding time, of every tile format (LAS, LAZ, glb,
## GeoJSON) over the demo region's tileset leaves, and the glb per level of detail, with
## the geometric stand-in and with the shipped network (docs/benchmarks.md).
bench-formats: deps
	cargo build --release --locked -p treeon-server
	TREEON_LOG=warn ./target/release/treeon bench formats --data-dir $(DATA_DIR)
	TREEON_LOG=warn ./target/release/treeon bench formats --data-dir $(DATA_DIR) --model model/weights/local

## The service over a 1 024 km² mosaic (64 × 64 copies of the demo region in VRTs):
## startup, memory, tileset.json, subtrees and the bytes of three views (docs/benchmarks.md).
bench-scale: deps
	cargo build --release --locked -p treeon-server
	python3 tests/bench/scale.py --bin target/release/treeon --work target/bench-scale

## Cached-tile throughput and p50/p99 latency beside nginx serving the same bytes as static
## files, under wrk (docs/benchmarks.md): every content tile of the demo region, every
## format, identity, gzip and br, and 304 revalidations. Servers pinned to CPU 0, wrk to
## CPU 1 (BENCH_SERVE_ARGS: e.g. --duration 5 --connections 16).
APT_BENCH_SERVE := wrk nginx libnginx-mod-http-brotli-static util-linux
BENCH_SERVE_ARGS ?=
bench-serve: deps
	@missing=""; for p in $(APT_BENCH_SERVE); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $$missing; \
	fi
	cargo build --release --locked -p treeon-server
	python3 tests/bench/serve.py --bin target/release/treeon $(BENCH_SERVE_ARGS)

## Cold tiles: every content tile of the demo region computed without a cache, by the
## shipped network on the CPU (MODEL=stand-in: the geometric stand-in), the time split per
## stage and the share outside inference (docs/benchmarks.md).
MODEL ?= model/weights/local
bench-cold: deps
	cargo build --release --locked -p treeon-server
	TREEON_LOG=warn ./target/release/treeon bench cold --data-dir $(DATA_DIR) --model $(MODEL) --backend cpu

## Each epoch a `treeon-train fit --keep-epochs` run kept, scored on kootenay's real crowns
## beside its validation loss, to choose an epoch by (docs/evaluation.md):
## make real-epochs RUN=target/runs/NAME
real-epochs: deps
	@test -n "$(RUN)" || { echo "name the run: make real-epochs RUN=target/runs/NAME"; exit 1; }
	cargo build --release --locked -p treeon-server
	python3 trainer/scripts/real_epochs.py $(RUN) --bin target/release/treeon

## A held-out real survey: pycrown's coloured LiDAR painted into an orthophoto, its trees
## reconstructed from that and its CHM, and each cloud compared with the LiDAR points of its
## crown (docs/evaluation.md, "A held-out real survey"): make real-survey [MODEL=DIR]
SURVEY_OUT ?= target/real-survey
real-survey: deps deps-test
	@test -n "$(TREEON_REAL_DATA)" || { echo "set TREEON_REAL_DATA to the real datasets"; exit 1; }
	cargo build --release --locked -p treeon-server
	mkdir -p $(SURVEY_OUT)
	$(PY) trainer/scripts/lidar_orthophoto.py $(TREEON_REAL_DATA)/pycrown/POINTS.laz $(SURVEY_OUT)/pycrown-ortho.tif
	./target/release/treeon quality-eval --orthophoto $(SURVEY_OUT)/pycrown-ortho.tif \
	    --chm $(TREEON_REAL_DATA)/pycrown/CHM.tif --max-crown-radius 8 --model $(MODEL) \
	    --lidar $(TREEON_REAL_DATA)/pycrown/POINTS.laz --out $(SURVEY_OUT)/pycrown
