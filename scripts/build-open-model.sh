#!/usr/bin/env bash
# Rebuilds the open face model from MediaPipe geometry and ../shared/data (no FLAME, nothing
# from SMIRK's assets), then the weightless bundle the trainer starts from:
#   1. a Python venv with mediapipe==0.10.21 (Apache-2.0; its face mesh runs offline);
#   2. 3D face-mesh landmarks of ../shared/data/{london,utkface} (prepare_landmarks.py --3d);
#   3. open-model/build_face_model.py: alignment, PCA bases, jaw, eyelids, embeddings, masks;
#   4. `smirk convert` into $WORK/open-face-model.bundle.
# Deterministic; about 10 minutes on 2 cores (mostly step 2, cached in $WORK afterwards).
set -euo pipefail
cd "$(dirname "$0")/.."
SHARED="${SMIRK_SHARED:-../shared}"
WORK="${OPEN_MODEL_WORK:-$HOME/.cache/smirk-rs/open-model}"
VENV="${SMIRK_VENV:-$HOME/.cache/smirk-rs/venv}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-rs/target}"
mkdir -p "$WORK"

if ! "$VENV/bin/python" -c "import mediapipe" 2>/dev/null; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "mediapipe==0.10.21" "numpy<2" pillow
fi
for d in london utkface; do
  if [ ! -f "$WORK/$d-3d.npz" ]; then
    echo "3D landmarks of $SHARED/data/$d ..." >&2
    "$VENV/bin/python" native-trainer/scripts/prepare_landmarks.py "$SHARED/data/$d" --3d --out "$WORK/$d-3d.npz"
  fi
done
"$VENV/bin/python" open-model/build_face_model.py --landmarks-dir "$WORK" --out "$WORK/build"

cargo build --release -p smirk --bin smirk
"$CARGO_TARGET_DIR/release/smirk" convert \
  --flame "$WORK/build/open_face_model.npz" --assets "$WORK/build/assets" \
  --out "$WORK/open-face-model.bundle" \
  --model-name "smirk-rs open face model v1 (MediaPipe mesh topology; bases from 3D MediaPipe landmarks of the London set and UTKFace; open-model/build_face_model.py)" \
  --model-licence "learned from London Face Research Lab (CC-BY 4.0) and UTKFace (non-commercial research only) photos; mesh topology from mediapipe (Apache-2.0)" \
  --assets-name "smirk-rs open model assets (eyelids, embeddings, masks from MediaPipe contours; open-model/build_face_model.py)" \
  --assets-licence "Apache-2.0 (mediapipe topology) / as the model"
echo "wrote $WORK/open-face-model.bundle" >&2
