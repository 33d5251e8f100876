#!/usr/bin/env bash
# The wasm test suites: tests/wasm.rs (the core as wasm32, parity and bad input) under
# wasm-bindgen-test-runner in Node, then the npm package (pkg/test/*.test.mjs) under Node's
# test runner. Builds pkg/wasm first; installs the wasm target and a wasm-bindgen-cli of the
# Cargo.lock version when they are missing. Reads fixtures from ../shared (or $SMIRK_SHARED).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-wasm-target}"

scripts/build-pkg.sh
export CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUNNER=wasm-bindgen-test-runner
# Node's default heap is enough; the wasm memory holds the 53 MB FLAME pickle and the bundle.
cargo test --release --target wasm32-unknown-unknown --no-default-features --test wasm -- --nocapture

node --test pkg/test/
