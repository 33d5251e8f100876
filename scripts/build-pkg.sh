#!/usr/bin/env bash
# Build the npm package's wasm: the core for wasm32-unknown-unknown, then wasm-bindgen's ES
# module glue. Two builds (build outputs, git-ignored):
#   pkg/wasm/         the CPU backend (burn flex) only: small, always loaded
#   pkg/wasm-webgpu/  with the `wgpu` feature (burn-wgpu on the browser's WebGPU and the GPU
#                     rasterizer; the CPU backend too, for the fallback): loaded by index.js only
#                     for backend "auto"/"webgpu" where navigator.gpu has an adapter.
# SMIRK_PKG_WEBGPU=0 skips the second (then "auto" is the CPU and "webgpu" is refused).
# Both are WebAssembly SIMD128 builds with burn's `simd` kernels (.cargo/config.toml and the
# wasm32 dependencies in Cargo.toml): every browser with WebGPU, and Node >= 16.4, has SIMD128,
# and it is ~3x faster than scalar wasm, so no plain build is made.
# Installs the wasm target and a wasm-bindgen-cli of exactly the wasm-bindgen version in
# Cargo.lock when they are missing. wasm-opt (binaryen) is used when present.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-wasm-target}"

rustup target add wasm32-unknown-unknown >/dev/null 2>&1 || true
scripts/install-wasm-bindgen.sh
wasm="$CARGO_TARGET_DIR/wasm32-unknown-unknown/release/smirk.wasm"

# build FEATURES OUT_DIR [wasm-bindgen flags...]
build() {
  local features="$1" out="$2"
  shift 2
  cargo build --release --target wasm32-unknown-unknown --no-default-features $features --lib
  rm -rf "$out"
  wasm-bindgen --target web --out-dir "$out" --out-name smirk "$@" "$wasm"
  if command -v wasm-opt >/dev/null; then
    wasm-opt -O3 --enable-simd --enable-bulk-memory --enable-nontrapping-float-to-int --enable-sign-ext \
      --enable-mutable-globals "$out/smirk_bg.wasm" -o "$out/smirk_bg.wasm"
  fi
  ls -l "$out/smirk_bg.wasm"
}

build "" pkg/wasm
if [[ "${SMIRK_PKG_WEBGPU:-1}" == 1 ]]; then
  # Without its 7 MB name section: the function names only serve stack traces.
  build "--features wgpu" pkg/wasm-webgpu --remove-name-section
else
  rm -rf pkg/wasm-webgpu
fi

# The open default bundle, what `Smirk.load()` without a bundle loads (generated copy).
if [[ -f assets/smirk-open.bundle ]]; then
  mkdir -p pkg/models
  install -m 0644 assets/smirk-open.bundle pkg/models/smirk-open.bundle
fi
