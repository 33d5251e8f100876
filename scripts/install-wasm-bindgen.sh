#!/usr/bin/env bash
# Install wasm-bindgen-cli (wasm-bindgen, wasm-bindgen-test-runner) at exactly the version of
# the wasm-bindgen crate in Cargo.lock, unless that version is already on PATH: the glue it
# generates must match the crate. `--locked` first; if the registry lacks one of the CLI's
# locked dependencies, without it (same CLI version, its dependencies resolved afresh).
set -euo pipefail
cd "$(dirname "$0")/.."
want=$(grep -A1 '^name = "wasm-bindgen"$' Cargo.lock | sed -n 's/^version = "\(.*\)"$/\1/p')
have=$(wasm-bindgen --version 2>/dev/null | awk '{print $2}' || true)
if [ "$have" != "$want" ]; then
    echo "installing wasm-bindgen-cli $want (found: ${have:-none})"
    export CARGO_TARGET_DIR="$HOME/.cache/wasm-bindgen-cli-target"
    cargo install wasm-bindgen-cli --version "$want" --locked \
        || cargo install wasm-bindgen-cli --version "$want"
fi
