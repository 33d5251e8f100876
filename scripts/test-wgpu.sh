#!/usr/bin/env bash
# The parity tests on burn's wgpu backend (natively): FLAME, encoder, translator, bundle and
# pipeline against the same fixtures and tolerances as on the CPU, and the GPU rasterizer
# (tests/gpu_render.rs) against the CPU one and the official renders. On a machine without a GPU
# this is Mesa's lavapipe (a CPU Vulkan driver), installed with apt when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-rs/target}"
if ! ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1; then
  if [[ "$(id -u)" != 0 ]]; then
    echo "error: no Vulkan driver; install Debian's mesa-vulkan-drivers" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers >/dev/null
fi
# wgpu's Wayland probe wants a runtime dir even headless.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
SMIRK_TEST_DEVICE=wgpu cargo test --release --features wgpu \
  --test flame --test networks --test bundle --test pipeline --test gpu_render
