#!/usr/bin/env bash
# The glTF export under the Khronos validator (npm gltf-validator, pinned in tests/gltf/):
# `smirk reconstruct --glb` on a sample photo with the open default, `smirk track --glb` on the
# first frames of a sample clip (when ffmpeg is there), and the animated and
# strongest-10-targets exports that tests/gltf.rs writes when SMIRK_GLTF_OUT is set. Fails on
# any validator error; warnings are printed.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-rs/target}"
export SMIRK_SHARED="${SMIRK_SHARED:-$(cd .. && pwd)/shared}"
out=out/gltf
rm -rf "$out" && mkdir -p "$out"

cargo build --release --workspace
"$CARGO_TARGET_DIR/release/smirk" reconstruct --image "$SMIRK_SHARED/assets/smirk/samples/test_image1.png" \
  --out "$out/reconstruct" --glb
files=("$out/reconstruct/mesh.glb" "$out/animated.glb" "$out/strongest10.glb")
if command -v ffmpeg >/dev/null; then
  "$CARGO_TARGET_DIR/release/smirk" track --video "$SMIRK_SHARED/assets/smirk/samples/dafoe.mp4" \
    --max-frames 8 --no-rerender --out "$out/track" --glb
  files+=("$out/track/animation.glb")
fi
SMIRK_GLTF_OUT="$PWD/$out" cargo test --release --workspace --test gltf animation_keys_pose_as_flame_at_rest

(cd tests/gltf && npm ci --no-audit --no-fund --loglevel=error)
node tests/gltf/validate.mjs "${files[@]}"
