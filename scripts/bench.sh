#!/usr/bin/env bash
# Speed side by side, batch 1, 224x224, on this machine: our encoder and translator
# against onnxruntime natively (Python, 1 thread and its default) and in Node (onnxruntime-web's
# wasm backend, 1 thread) on the same networks and weights; FLAME, renderer and the pipeline;
# the wgpu path natively (lavapipe where there is no GPU) with first-run cost apart from the
# steady state; peak resident size of every process. Writes bench/RESULTS.md, or the file
# BENCH_RESULTS names (another machine's table beside it), and the raw JSON lines to
# out/bench/results.jsonl.
#
#   scripts/bench.sh                      # everything
#   BENCH_PAUSE_TRAINER=1 scripts/bench.sh  # SIGSTOP a running `smirk-trainer` while timing, SIGCONT after
#   BENCH_ITERS=20 BENCH_ITERS_BIG=5 BENCH_WGPU=0 BENCH_VARIANTS=0 ...
#   BENCH_ROUNDS=3 scripts/bench.sh       # the native ours / onnxruntime rows 3 times, interleaved
#
# Natively each network runs defaults against defaults (ours on every core, onnxruntime's
# default threads) and one thread against one thread (`smirk --threads 1`, onnxruntime's
# intra-op 1). BENCH_VARIANTS=1 (default) also times what the shipped builds replaced, for
# before/after in one run: natively the same binary with `--burn-kernels` (the folded networks
# on burn flex's convolutions instead of src/kernels). BENCH_SCALAR=1 also builds the wasm package without
# SIMD128 (RUSTFLAGS=-C target-feature=-simd128, a separate target dir, wasm-bindgen output in
# out/bench/pkg-scalar/), the build shipped two rounds ago.
#
# Needs: a Rust toolchain, Node/npm, python3 (a venv with onnxruntime, onnx, numpy is made at
# $BENCH_VENV), ../shared (or SMIRK_SHARED), and for wgpu a Vulkan driver (mesa-vulkan-drivers).
# Generated models, checkpoints and bundles go to out/bench/ (git-ignored).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
shared="$(cd "${SMIRK_SHARED:-../shared}" && pwd)"
ref="$shared/reference"
out=out/bench
iters="${BENCH_ITERS:-20}"
big="${BENCH_ITERS_BIG:-5}"
wgpu="${BENCH_WGPU:-1}"
variants="${BENCH_VARIANTS:-1}"
scalar="${BENCH_SCALAR:-0}"
results_md="${BENCH_RESULTS:-bench/RESULTS.md}"
venv="${BENCH_VENV:-$HOME/.cache/smirk-rs/bench-venv}"
native_target="${CARGO_TARGET_DIR:-$HOME/.cache/smirk-rs/target}"
wasm_target="${WASM_TARGET_DIR:-$HOME/.cache/smirk-wasm-target}"
mkdir -p "$out"

step() { echo "== $*" >&2; }
abs() { echo "$root/$1"; }
# Builds run niced (the machine is shared); the timed runs do not.
build_nice="${BENCH_BUILD_NICE:-15}"
cargo() { nice -n "$build_nice" env cargo "$@"; }

# ---- builds (the two native binaries are copied out: both are target/release/smirk)
step "native builds"
CARGO_TARGET_DIR="$native_target" cargo build --release --bin smirk
cp "$native_target/release/smirk" "$out/smirk-cpu"
if [[ "$wgpu" == 1 ]]; then
  CARGO_TARGET_DIR="$native_target" cargo build --release --features wgpu --bin smirk
  cp "$native_target/release/smirk" "$out/smirk-wgpu"
fi
step "wasm package"
CARGO_TARGET_DIR="$wasm_target" nice -n "$build_nice" scripts/build-pkg.sh
if [[ "$scalar" == 1 ]]; then
  step "wasm package without SIMD128 (the scalar build shipped before, for comparison)"
  wasm_scalar_target="${WASM_SCALAR_TARGET_DIR:-$HOME/.cache/smirk-wasm-scalar-target}"
  CARGO_TARGET_DIR="$wasm_scalar_target" RUSTFLAGS="-C target-feature=-simd128" \
    cargo build --release --target wasm32-unknown-unknown --no-default-features --lib
  rm -rf "$out/pkg-scalar"
  mkdir -p "$out/pkg-scalar"
  cp pkg/index.js pkg/index.d.ts pkg/package.json "$out/pkg-scalar/"
  wasm-bindgen --target web --out-dir "$out/pkg-scalar/wasm" --out-name smirk \
    "$wasm_scalar_target/wasm32-unknown-unknown/release/smirk.wasm"
fi
if [[ ! -d bench/wasm/node_modules/onnxruntime-web ]]; then
  (cd bench/wasm && npm ci --no-audit --no-fund)
fi
if [[ ! -x "$venv/bin/python" ]]; then
  python3 -m venv "$venv"
fi
if ! "$venv/bin/python" -c "import onnxruntime, onnx, numpy" 2>/dev/null; then
  "$venv/bin/pip" install -q onnxruntime onnx numpy
fi
py="$venv/bin/python"

# ---- the models: translator ONNX + checkpoints with identical weights, bundles, a face
step "models"
"$py" bench/make_models.py --reference "$ref" --out "$out" --data "$shared/data/london"
smirk="$out/smirk-cpu"
for tag in fixture released; do
  if [[ ! -f "$out/$tag.bundle" || "$out/smirk_$tag.pt" -nt "$out/$tag.bundle" ]]; then
    "$smirk" convert --flame "$ref/flame_synthetic.npz" --assets "$shared/assets/smirk" \
      --checkpoint "$out/smirk_$tag.pt" --out "$out/$tag.bundle" \
      --model-name "synthetic FLAME-structured model (test fixture)" --weights-name "RANDOM weights (benchmark)"
  fi
done
face_image="$(cat "$out/face.txt")"
step "agreement (same network, same weights on both sides)"
"$py" bench/check_agreement.py --smirk "$smirk" --reference "$ref" --dir "$out" | tee "$out/agreement.txt"
rm -f "$out/agreement_simd.txt" "$out/agreement_wasm_simd.txt"
if [[ "$scalar" == 1 ]]; then
  (cd bench/wasm && node compare.mjs "$(abs "$out/pkg-scalar")" "$root/pkg" "$(abs "$out/fixture.bundle")" \
    "$face_image" "$(abs "$out/face.json")") | tee "$out/agreement_wasm_scalar.txt"
fi

# ---- timing
results="$out/results.jsonl"
: >"$results"
paused=""
resume() {
  if [[ -n "$paused" ]]; then
    kill -CONT $paused 2>/dev/null || true
    echo "resumed smirk-trainer ($paused)" >&2
    paused=""
  fi
}
trap resume EXIT INT TERM
was_paused=0
if [[ "${BENCH_PAUSE_TRAINER:-0}" == 1 ]]; then
  # `smirk-trainer` and copies of it such as `smirk-trainer-open` (a process name is cut to 15
  # characters: `smirk-trainer-o`).
  paused="$(pgrep '^smirk-trainer' | tr '\n' ' ' || true)"
  if [[ -n "$paused" ]]; then
    kill -STOP $paused
    was_paused=1
    echo "paused smirk-trainer ($paused) while timing" >&2
  fi
fi
t_start=$(date +%s)
uptime >"$out/load_before.txt"
ps -eo pid,pcpu,comm --sort=-pcpu | head -6 >>"$out/load_before.txt"

# record ID CMD...: run CMD, keep its last stdout line (the JSON) under ID; failures are
# recorded, not fatal.
record() {
  local id="$1"
  shift
  local line rc=0
  line="$("$@" 2>"$out/$id.log" | tail -n 1)" || rc=$?
  if [[ $rc == 0 && "$line" == \{* ]]; then
    printf '{"id":"%s","result":%s}\n' "$id" "$line" >>"$results"
    echo "$id: $line" >&2
  else
    local err
    err="$(tail -n 3 "$out/$id.log" | tr '\n"\\' '   ' | cut -c1-300)"
    printf '{"id":"%s","error":"exit %s: %s"}\n' "$id" "$rc" "$err" >>"$results"
    echo "$id: FAILED (exit $rc), see $out/$id.log" >&2
  fi
}
ortpy() { "$py" bench/ort_bench.py "$@"; }
node_bench() { (cd bench/wasm && node bench.mjs "$@"); }
# Ours on one thread (the rows named "ours") and with its defaults, every core ("threads").
ours1() { "$smirk" --threads 1 "$@"; }

# BENCH_ROUNDS=N runs the ours / onnxruntime rows N times over, every row once a round, and
# the report takes each row's median round: a slow spell of the VM then falls on both sides
# (rounds of 8-40 calls here moved by 10-30% from one to the next).
rounds="${BENCH_ROUNDS:-1}"
for round in $(seq 1 "$rounds"); do
step "native CPU$([[ "$rounds" == 1 ]] || echo ", round $round of $rounds")"
# Each network's rows side by side: ours on 1 thread, onnxruntime on 1 thread, onnxruntime's
# default, ours by default (every core), so that each ratio compares runs seconds apart.
record native.encoder.ours ours1 bench --component encoder --checkpoint "$ref/smirk_random.pt" --iters "$iters"
record native.encoder.ort1 ortpy "$ref/smirk_encoder_random.onnx" --component encoder --threads 1 --iters "$iters"
record native.encoder.ortN ortpy "$ref/smirk_encoder_random.onnx" --component encoder --threads 0 --iters "$iters"
record native.encoder.threads "$smirk" bench --component encoder --checkpoint "$ref/smirk_random.pt" --iters "$iters"
record native.tr_fixture.ours ours1 bench --component translator --checkpoint "$ref/smirk_random.pt" --iters "$iters"
record native.tr_fixture.ort1 ortpy "$ref/smirk_generator_random.onnx" --component translator --threads 1 --iters "$iters"
record native.tr_fixture.ortN ortpy "$ref/smirk_generator_random.onnx" --component translator --threads 0 --iters "$iters"
record native.tr_fixture.threads "$smirk" bench --component translator --checkpoint "$ref/smirk_random.pt" --iters "$iters"
record native.tr_released.ours ours1 bench --component translator --checkpoint "$out/smirk_released.pt" --iters "$big"
record native.tr_released.ort1 ortpy "$out/generator_released.onnx" --component translator --threads 1 --iters "$big"
record native.tr_released.ortN ortpy "$out/generator_released.onnx" --component translator --threads 0 --iters "$big"
record native.tr_released.threads "$smirk" bench --component translator --checkpoint "$out/smirk_released.pt" --iters "$big"
done
if [[ "$variants" == 1 ]]; then
  record native.encoder.burn ours1 bench --component encoder --checkpoint "$ref/smirk_random.pt" --iters "$iters" --burn-kernels
  record native.tr_fixture.burn ours1 bench --component translator --checkpoint "$ref/smirk_random.pt" --iters "$iters" --burn-kernels
  record native.tr_released.burn ours1 bench --component translator --checkpoint "$out/smirk_released.pt" --iters "$big" --burn-kernels
fi
record native.flame.ours "$smirk" bench --component flame --bundle "$out/fixture.bundle" --iters "$iters"
record native.render.ours "$smirk" bench --component render --bundle "$out/fixture.bundle" --iters "$iters"
record native.reconstruct.ours "$smirk" bench --component pipeline --bundle "$out/fixture.bundle" \
  --image "$face_image" --landmarks "$out/face.npy" --iters "$iters"
record native.edit_released.ours "$smirk" bench --component pipeline --bundle "$out/released.bundle" \
  --image "$face_image" --landmarks "$out/face.npy" --edit jaw=0.3 --iters "$big"

step "wasm in Node"
record wasm.encoder.ort node_bench ort --model "$ref/smirk_encoder_random.onnx" --component encoder --iters "$iters"
record wasm.tr_fixture.ort node_bench ort --model "$ref/smirk_generator_random.onnx" --component translator --iters "$iters"
record wasm.tr_released.ort node_bench ort --model "$(abs "$out/generator_released.onnx")" --component translator --iters "$big"
record wasm.reconstruct.ours node_bench smirk --bundle "$(abs "$out/fixture.bundle")" --image "$face_image" \
  --landmarks "$(abs "$out/face.json")" --mode reconstruct --iters "$iters"
record wasm.edit_released.ours node_bench smirk --bundle "$(abs "$out/released.bundle")" --image "$face_image" \
  --landmarks "$(abs "$out/face.json")" --mode edit --iters "$big"
if [[ "$scalar" == 1 ]]; then
  record wasm.reconstruct.scalar node_bench smirk --pkg "$(abs "$out/pkg-scalar")" --bundle "$(abs "$out/fixture.bundle")" \
    --image "$face_image" --landmarks "$(abs "$out/face.json")" --mode reconstruct --iters "$iters"
  record wasm.edit_released.scalar node_bench smirk --pkg "$(abs "$out/pkg-scalar")" --bundle "$(abs "$out/released.bundle")" \
    --image "$face_image" --landmarks "$(abs "$out/face.json")" --mode edit --iters "$big"
fi

if [[ "$wgpu" == 1 ]]; then
  step "wgpu (natively)"
  export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
  w="$out/smirk-wgpu"
  wt="${BENCH_WGPU_TIMEOUT:-300}"
  wi="${BENCH_ITERS_WGPU:-3}"  # lavapipe is slow: the released translator takes ~16 s a call here
  record wgpu.encoder.ours timeout "$wt" "$w" bench --device wgpu --component encoder --checkpoint "$ref/smirk_random.pt" --iters "$wi"
  record wgpu.tr_fixture.ours timeout "$wt" "$w" bench --device wgpu --component translator --checkpoint "$ref/smirk_random.pt" --iters "$wi"
  record wgpu.tr_released.ours timeout "$wt" "$w" bench --device wgpu --component translator --checkpoint "$out/smirk_released.pt" \
    --iters 1 --warmup 0
  record wgpu.flame.ours timeout "$wt" "$w" bench --device wgpu --component flame --bundle "$out/fixture.bundle" --iters "$wi"
  record wgpu.reconstruct.ours timeout "$wt" "$w" bench --device wgpu --component pipeline --bundle "$out/fixture.bundle" \
    --image "$face_image" --landmarks "$out/face.npy" --iters "$wi"
  vulkaninfo --summary 2>/dev/null | grep -E "deviceName|driverName" | head -4 >"$out/wgpu_adapter.txt" || true
fi
t_end=$(date +%s)
resume

step "report"
"$py" bench/report.py --results "$results" --dir "$out" --seconds $((t_end - t_start)) \
  --paused "$was_paused" >"$results_md"
echo "wrote $results_md" >&2
