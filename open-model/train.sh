#!/usr/bin/env bash
# Trains the open default's networks on ../shared/data with smirk-trainer and writes the
# committed bundle assets/smirk-open.bundle (f16), its training log and a results grid:
#   0. the weightless open face model bundle (scripts/build-open-model.sh, if missing);
#   1. pretraining: all three encoders on the landmark loss (open-model/configs/pretrain.toml);
#   2. core: expression encoder + translator, both SMIRK paths (open-model/configs/core.toml),
#      from stage 1's encoder;
#   3. a short core stage with the eye-closure and lip-gap terms, from stage 2's bundle;
#   4. a longer one with those terms weighted up, from stage 3's bundle;
#   then export as f16 into assets/, with the loss logs and the last grids in open-model/results/.
# About 3 hours on this 2-core CPU (96 px; 3,600 pretraining + 800 + 450 + 1,500 core iterations). For a GPU build: --device wgpu after building
# smirk-trainer with `--features wgpu`, and raise data.image_size / translator width with --set.
#   DEVICE=cpu open-model/train.sh [extra --set overrides for both stages]
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${OPEN_MODEL_WORK:-$HOME/.cache/smirk-rs/open-model}"
DEVICE="${DEVICE:-cpu}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-rs/target}"
FEATURES=()
[ "$DEVICE" = wgpu ] && FEATURES=(--features wgpu)
[ -n "${SKIP_BUILD:-}" ] || cargo build --release -p smirk-trainer "${FEATURES[@]}"
T="$CARGO_TARGET_DIR/release/smirk-trainer"
[ -f "$WORK/open-face-model.bundle" ] || bash scripts/build-open-model.sh
SETS=()
for s in "$@"; do SETS+=(--set "$s"); done

echo "== stage 1: pretraining the encoders" >&2
"$T" train --device "$DEVICE" --config open-model/configs/pretrain.toml \
  --set "model=\"$WORK/open-face-model.bundle\"" --set "output_dir=\"$WORK/runs/open-pretrain\"" "${SETS[@]}"
"$T" export --device "$DEVICE" --config open-model/configs/pretrain.toml \
  --set "model=\"$WORK/open-face-model.bundle\"" --set "output_dir=\"$WORK/runs/open-pretrain\"" "${SETS[@]}" \
  --checkpoint "$WORK/runs/open-pretrain" --out "$WORK/open-pretrained.bundle" \
  --weights-name "smirk-rs open default, stage 1 (encoders pretrained on landmarks)"

echo "== stage 2: core (reconstruction + cycle paths)" >&2
"$T" train --device "$DEVICE" --config open-model/configs/core.toml \
  --set "model=\"$WORK/open-pretrained.bundle\"" --set "output_dir=\"$WORK/runs/open-core\"" "${SETS[@]}"
"$T" export --device "$DEVICE" --config open-model/configs/core.toml \
  --set "model=\"$WORK/open-pretrained.bundle\"" --set "output_dir=\"$WORK/runs/open-core\"" "${SETS[@]}" \
  --checkpoint "$WORK/runs/open-core" --out "$WORK/open-core.bundle" \
  --weights-name "smirk-rs open default, stage 2 (core: reconstruction + cycle paths)"

# Stage 3: the core stage again, short, from stage 2's bundle, with the eye-closure and lip-gap
# terms (loss_weights.eye_closure / lip_gap): the mean landmark loss hardly sees an eye's
# aperture or a lip gap.
GAPS=(--set train.iterations=450 --set train.save_every=50 --set train.validate_every=150
  --set train.lr=3e-4 --set train.loss_weights.eye_closure=20.0 --set train.loss_weights.lip_gap=20.0)
echo "== stage 3: eye-closure and lip-gap fine-tuning" >&2
"$T" train --device "$DEVICE" --config open-model/configs/core.toml \
  --set "model=\"$WORK/open-core.bundle\"" --set "output_dir=\"$WORK/runs/open-gaps\"" "${GAPS[@]}" "${SETS[@]}"
"$T" export --device "$DEVICE" --config open-model/configs/core.toml \
  --set "model=\"$WORK/open-core.bundle\"" --set "output_dir=\"$WORK/runs/open-gaps\"" "${GAPS[@]}" "${SETS[@]}" \
  --checkpoint "$WORK/runs/open-gaps" --out "$WORK/open-gaps.bundle" --f16 \
  --weights-name "smirk-rs open default, stage 3 (v3: eye-closure and lip-gap terms, 450 iterations)"

# Stage 4: a longer run of the same core stage with the gap terms weighted up (150 / 100),
# 1,500 iterations (~40 min here), from stage 3's f16 bundle.
GAPS4=(--set train.iterations=1500 --set train.save_every=250 --set train.validate_every=500
  --set train.visualize_every=250 --set train.lr=3e-4
  --set train.loss_weights.eye_closure=150.0 --set train.loss_weights.lip_gap=100.0)
echo "== stage 4: gap terms 150 / 100" >&2
"$T" train --device "$DEVICE" --config open-model/configs/core.toml \
  --set "model=\"$WORK/open-gaps.bundle\"" --set "output_dir=\"$WORK/runs/open-gaps4\"" "${GAPS4[@]}" "${SETS[@]}"
mkdir -p assets open-model/results
"$T" export --device "$DEVICE" --config open-model/configs/core.toml \
  --set "model=\"$WORK/open-gaps.bundle\"" --set "output_dir=\"$WORK/runs/open-gaps4\"" "${GAPS4[@]}" "${SETS[@]}" \
  --checkpoint "$WORK/runs/open-gaps4" --out assets/smirk-open.bundle --f16 \
  --weights-name "smirk-rs open default v4: trained by smirk-trainer (open-model/train.sh) on UTKFace (90%) + London Face Research Lab neutral/Canada photos, 96 px, translator F=8 R=2; v3 fine-tuned 1,500 core iterations with the eye-closure and lip-gap terms at 150 / 100" \
  --weights-licence "trained on UTKFace (non-commercial research use only) and the London set (CC-BY 4.0): non-commercial research use"
for stage in pretrain core gaps gaps4; do
  cp "$WORK/runs/open-$stage/losses.jsonl" "open-model/results/$stage-losses.jsonl"
  grid=$(ls "$WORK/runs/open-$stage/grids/"*.png 2>/dev/null | sort | tail -1 || true)
  [ -n "$grid" ] && cp "$grid" "open-model/results/$stage-grid.png"
done
VENV="${SMIRK_VENV:-$HOME/.cache/smirk-rs/venv}"
"$VENV/bin/python" open-model/plot_losses.py open-model/results/pretrain-losses.jsonl \
  --keys landmark_loss_mp,expression_regularization --out open-model/results/pretrain-curves.png
"$VENV/bin/python" open-model/plot_losses.py open-model/results/core-losses.jsonl \
  --keys cycle_loss,total_first_path,reconstruction_loss,perceptual_msssim_loss,landmark_loss_mp \
  --out open-model/results/core-curves.png
for stage in gaps gaps4; do
  "$VENV/bin/python" open-model/plot_losses.py "open-model/results/$stage-losses.jsonl" \
    --keys eye_closure_loss,lip_gap_loss,landmark_loss_mp,cycle_loss --out "open-model/results/$stage-curves.png"
done
echo "wrote assets/smirk-open.bundle" >&2
