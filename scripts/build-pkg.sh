#!/usr/bin/env bash
# Build the npm package's wasm: the core for wasm32-unknown-unknown, then wasm-bindgen's ES
# module glue into pkg/wasm/ (a build output, git-ignored). Installs the wasm target and a
# wasm-bindgen-cli of exactly the wasm-bindgen version in Cargo.lock when they are missing.
# wasm-opt (binaryen) is used when present.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-wasm-target}"

rustup target add wasm32-unknown-unknown >/dev/null 2>&1 || true
scripts/install-wasm-bindgen.sh

cargo build --release --target wasm32-unknown-unknown --no-default-features --lib
wasm="$CARGO_TARGET_DIR/wasm32-unknown-unknown/release/smirk.wasm"
rm -rf pkg/wasm
wasm-bindgen --target web --out-dir pkg/wasm --out-name smirk "$wasm"
if command -v wasm-opt >/dev/null; then
    wasm-opt -O3 --enable-bulk-memory --enable-nontrapping-float-to-int --enable-sign-ext \
        --enable-mutable-globals pkg/wasm/smirk_bg.wasm -o pkg/wasm/smirk_bg.wasm
fi
ls -l pkg/wasm/smirk_bg.wasm
