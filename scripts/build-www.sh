#!/usr/bin/env bash
# Puts everything the demo page (www/) loads into place, offline-ready:
#   www/pkg/      the smirk npm package (built by scripts/build-pkg.sh when pkg/wasm/ is missing)
#   www/vendor/   MediaPipe face mesh from npm (www/package.json + package-lock.json, npm ci)
#   www/models/default.bundle  the open default (assets/smirk-open.bundle), or with
#                 SMIRK_DEMO_BUNDLE=fixtures the test fixtures' random weights (the page says so)
# All three are generated and gitignored. SMIRK_REBUILD=1 redoes them all.
set -euo pipefail
cd "$(dirname "$0")/.."
shared="${SMIRK_SHARED:-../shared}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-rs/target}"
rebuild="${SMIRK_REBUILD:-0}"

# 1. the wasm package
if [[ "$rebuild" == 1 || ! -d pkg/wasm ]]; then
  if [[ ! -x scripts/build-pkg.sh && ! -f scripts/build-pkg.sh ]]; then
    echo "error: pkg/wasm/ is missing and there is no scripts/build-pkg.sh to build it" >&2
    exit 1
  fi
  bash scripts/build-pkg.sh
fi
rm -rf www/pkg
mkdir -p www/pkg
for f in pkg/*; do
  case "$(basename "$f")" in
    node_modules|test|models|*.tgz) ;;
    *) cp -R "$f" www/pkg/ ;;
  esac
done

# 2. MediaPipe face mesh, vendored from npm (its tarball carries the models and wasm files)
if [[ "$rebuild" == 1 || ! -f www/node_modules/@mediapipe/face_mesh/face_mesh.js \
      || www/package-lock.json -nt www/node_modules/.package-lock.json ]]; then
  (cd www && npm ci --ignore-scripts --no-audit --no-fund)
fi
rm -rf www/vendor
mkdir -p www/vendor/face_mesh
install -m 0644 www/node_modules/@mediapipe/face_mesh/* www/vendor/face_mesh/

# 3. the default bundle: the project's open default (assets/smirk-open.bundle: an open face
#    model built from MediaPipe geometry and weights trained by smirk-trainer, no FLAME);
#    SMIRK_DEMO_BUNDLE=fixtures makes it from the test fixtures instead (random weights)
mkdir -p www/models
if [[ "${SMIRK_DEMO_BUNDLE:-open}" != fixtures && -f assets/smirk-open.bundle ]]; then
  install -m 0644 assets/smirk-open.bundle www/models/default.bundle
else
  cargo build --release --bin smirk
  smirk="$CARGO_TARGET_DIR/release/smirk"
  "$smirk" convert --flame "$shared/reference/flame_synthetic_py2.pkl" \
    --assets "$shared/assets/smirk" --checkpoint "$shared/reference/smirk_random.pt" --f16 \
    --model-name "synthetic FLAME-structured model (test fixture)" \
    --weights-name "RANDOM weights (test fixture)" \
    --out www/models/default.bundle.tmp
  mv www/models/default.bundle.tmp www/models/default.bundle
fi
echo "www/ is ready: pkg/, vendor/face_mesh/, models/default.bundle"
