#!/usr/bin/env bash
# Build the npm package's wasm: the core for wasm32-unknown-unknown, then wasm-bindgen's ES
# module glue. Two builds (build outputs, git-ignored):
#   pkg/wasm/         the CPU backend (burn flex) only: small, always loaded
#   pkg/wasm-webgpu/  with the `wgpu` feature (burn-wgpu on the browser's WebGPU and the GPU
#                     rasterizer; the CPU backend too, for the fallback): loaded by index.js only
#                     for backend "auto"/"webgpu" where navigator.gpu has an adapter.
# SMIRK_PKG_WEBGPU=0 skips the second (then "auto" is the CPU and "webgpu" is refused).
# SMIRK_PKG_ONLY=cpu or SMIRK_PKG_ONLY=webgpu builds that one alone and leaves the other as it is
# (scripts/serve-demo.sh serves the page on the CPU build and makes the WebGPU one after).
# Each build is made in a staging folder and moved into place when complete, so that no reader
# sees a half-written wasm-bindgen output.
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
  local stage="$CARGO_TARGET_DIR/pkg-staging/$(basename "$out")"
  rm -rf "$stage"
  wasm-bindgen --target web --out-dir "$stage" --out-name smirk "$@" "$wasm"
  if command -v wasm-opt >/dev/null; then
    wasm-opt -O3 --enable-simd --enable-bulk-memory --enable-nontrapping-float-to-int --enable-sign-ext \
      --enable-mutable-globals "$stage/smirk_bg.wasm" -o "$stage/smirk_bg.wasm"
  fi
  rm -rf "$out"
  mv "$stage" "$out"
  ls -l "$out/smirk_bg.wasm"
}

only="${SMIRK_PKG_ONLY:-}"
case "$only" in
  ""|cpu|webgpu) ;;
  *) echo "error: SMIRK_PKG_ONLY=$only: expected cpu or webgpu" >&2; exit 1 ;;
esac
if [[ "$only" != webgpu ]]; then
  build "" pkg/wasm
fi
if [[ "$only" == webgpu || ( -z "$only" && "${SMIRK_PKG_WEBGPU:-1}" == 1 ) ]]; then
  # Without its 7 MB name section: the function names only serve stack traces.
  build "--features wgpu" pkg/wasm-webgpu --remove-name-section
elif [[ -z "$only" ]]; then
  rm -rf pkg/wasm-webgpu
fi

# The open default bundle, what `Smirk.load()` without a bundle loads (generated copy).
if [[ -f assets/smirk-open.bundle ]]; then
  mkdir -p pkg/models
  install -m 0644 assets/smirk-open.bundle pkg/models/smirk-open.bundle
fi
