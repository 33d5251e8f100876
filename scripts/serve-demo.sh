#!/usr/bin/env bash
# The browser demo in one command: builds what www/ needs (the wasm package, MediaPipe vendored
# from npm and PyPI, the default bundle: scripts/build-www.sh) and serves www/ on
# http://localhost:8080 (PORT=... to change, BIND=... the address). Works offline once built.
#
# The page is up as soon as the CPU wasm is built. The WebGPU wasm (pkg/wasm-webgpu/, the longest
# build) is then made in the background and moved into www/pkg/ in one step when complete: until
# then the page runs on the CPU backend (its "Backend note" says why), and a reload afterwards
# picks WebGPU up. Its log: out/serve-demo-webgpu.log. Ctrl-C stops the server and that build.
# Typical times on 2 cores, first run: wasm-bindgen-cli 4 min (once), CPU wasm 5 min, then the
# page; WebGPU wasm 13 min more in the background. Once built: seconds.
# SMIRK_REBUILD=1 rebuilds both wasm builds (the CPU one first); SMIRK_PKG_WEBGPU=0 makes no
# WebGPU build.
set -euo pipefail
cd "$(dirname "$0")/.."
port="${PORT:-8080}"
rebuild="${SMIRK_REBUILD:-0}"
webgpu="${SMIRK_PKG_WEBGPU:-1}"
start=$SECONDS

took() { local s=$((SECONDS - $1)); printf '%dm%02ds' $((s / 60)) $((s % 60)); }
# step "what" "typical time" command...: runs it with a heading and how long it took
step() {
  local what="$1" typical="$2" t0=$SECONDS
  shift 2
  echo "==> $what (typically $typical)"
  "$@"
  echo "==> $what: done in $(took "$t0")"
}

# 1. the CPU wasm, when missing (or SMIRK_REBUILD=1): the page needs it
if [[ "$rebuild" == 1 || ! -d pkg/wasm ]]; then
  step "wasm-bindgen-cli, installed when missing" "4 min on 2 cores the first time, else instant" \
    bash scripts/install-wasm-bindgen.sh
  step "building the CPU wasm (pkg/wasm/)" "5 min on 2 cores from scratch, about 1 min after a change" \
    env SMIRK_PKG_ONLY=cpu bash scripts/build-pkg.sh
fi

# 2. the rest of www/ (copies pkg/ into www/pkg/; the wasm is built above, so SMIRK_REBUILD=0)
step "putting www/ together (vendored MediaPipe, default bundle)" "seconds; npm and PyPI downloads the first time" \
  env SMIRK_REBUILD=0 bash scripts/build-www.sh

# 3. the WebGPU wasm, in the background, when missing (or SMIRK_REBUILD=1)
mkdir -p out
log=out/serve-demo-webgpu.log
builder=
if [[ "$webgpu" == 1 && ( "$rebuild" == 1 || ! -d pkg/wasm-webgpu ) ]]; then
  rm -rf www/pkg/wasm-webgpu # a stale copy must not stand in for the build under way
  echo "==> building the WebGPU wasm (pkg/wasm-webgpu/) in the background (typically 13 min on 2 cores" \
    "from scratch): the page runs on the CPU until it is done, then reload it; log: $log"
  set -m # its own process group, so that Ctrl-C here can stop all of it
  (
    t0=$SECONDS
    if SMIRK_PKG_ONLY=webgpu bash scripts/build-pkg.sh >"$log" 2>&1; then
      # into place in one rename: the page sees either no wasm-webgpu/ (and uses the CPU) or all of it
      rm -rf www/pkg/.wasm-webgpu.tmp
      cp -R pkg/wasm-webgpu www/pkg/.wasm-webgpu.tmp
      rm -rf www/pkg/wasm-webgpu
      mv -T www/pkg/.wasm-webgpu.tmp www/pkg/wasm-webgpu
      echo "==> WebGPU wasm ready after $(took "$t0"): reload the page to use WebGPU"
    else
      echo "==> the WebGPU wasm build failed after $(took "$t0") (see $log); the page stays on the CPU backend" >&2
    fi
  ) &
  builder=$!
  set +m
elif [[ "$webgpu" != 1 ]]; then
  echo "==> no WebGPU wasm (SMIRK_PKG_WEBGPU=$webgpu): the page runs on the CPU backend"
fi

stop_builder() {
  if [[ -n "$builder" ]] && kill -0 "$builder" 2>/dev/null; then
    echo "stopping the WebGPU wasm build (its log: $log)"
    kill -TERM -- "-$builder" 2>/dev/null || true
  fi
}
trap stop_builder EXIT

echo "==> serving www/ on http://localhost:$port/ ($(took "$start") after the start; Ctrl-C to stop)"
cd www
python3 -m http.server "$port" --bind "${BIND:-127.0.0.1}"
