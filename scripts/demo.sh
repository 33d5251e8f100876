#!/usr/bin/env bash
# Builds smirk, makes a bundle from the test fixtures (synthetic FLAME + RANDOM weights: the
# pictures show the machinery, not a real face fit), reconstructs and edits a sample photo.
# Outputs land in out/demo/.
set -euo pipefail
cd "$(dirname "$0")/.."
shared="${SMIRK_SHARED:-../shared}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-rs/target}"
cargo build --release --bin smirk
smirk="$CARGO_TARGET_DIR/release/smirk"
mkdir -p out/demo
"$smirk" convert --flame "$shared/reference/flame_synthetic_py2.pkl" --assets "$shared/assets/smirk" \
  --checkpoint "$shared/reference/smirk_random.pt" --f16 \
  --model-name "synthetic FLAME-structured model (test fixture)" --weights-name "RANDOM weights (test fixture)" \
  --out out/demo/fixtures.bundle
"$smirk" reconstruct --bundle out/demo/fixtures.bundle --image "$shared/assets/smirk/samples/test_image2.png" \
  --out out/demo/reconstruction
"$smirk" edit --bundle out/demo/fixtures.bundle --image "$shared/assets/smirk/samples/test_image2.png" \
  --params out/demo/reconstruction/params.json --set jaw=0.3,expression.3=1.5 --out out/demo/edit.png
echo "done: see out/demo/reconstruction/ (params.json, mesh.obj, render.png, overlay.png, synth.png) and out/demo/edit.png"
