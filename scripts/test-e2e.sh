#!/usr/bin/env bash
# Browser end-to-end test of the demo page: Debian's chromium (never a downloaded browser) driven
# by playwright-core, against www/ served on localhost. Runs the scenario on WebGPU (chromium's
# SwiftShader adapter, ?backend=webgpu; it also loses the device on purpose and checks the CPU
# fallback) and forced to the CPU backend; screenshots land in tests/e2e/artifacts/.
# video.test.mjs then tracks a clip (made with ffmpeg from ../shared, in a temp folder) in the
# Video panel.
# SMIRK_E2E_REQUIRE_WEBGPU=1 fails when chromium gives no WebGPU adapter (by default that run
# then checks the CPU fallback only and says so).
# Installs what it needs: apt chromium when missing, npm ci in tests/e2e, and what www/ loads
# (scripts/build-www.sh: the wasm package, vendored MediaPipe, the default bundle).
set -euo pipefail
cd "$(dirname "$0")/.."
export SMIRK_SHARED="${SMIRK_SHARED:-$(cd .. && pwd)/shared}"
chromium="${CHROMIUM:-/usr/bin/chromium}"

if [[ ! -x "$chromium" ]]; then
  if [[ "$(id -u)" != 0 ]]; then
    echo "error: $chromium is missing; install Debian's chromium (apt-get install chromium)" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi

bash scripts/build-www.sh
(cd tests/e2e && npm ci --no-audit --no-fund --loglevel=error)

mkdir -p tests/e2e/artifacts
port="${SMIRK_E2E_PORT:-8181}"
python3 -m http.server "$port" --bind 127.0.0.1 --directory www >tests/e2e/artifacts/server.log 2>&1 &
server=$!
trap 'kill "$server" 2>/dev/null || true' EXIT
for _ in $(seq 50); do
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then break; fi
  sleep 0.2
done

SMIRK_E2E_URL="http://127.0.0.1:$port/" CHROMIUM="$chromium" \
  node --test --test-concurrency=1 --test-reporter=spec tests/e2e/demo.test.mjs tests/e2e/video.test.mjs
# The glTF viewer (www/gltf.html) on the animated export scripts/test-gltf.sh writes.
SMIRK_E2E_URL="http://127.0.0.1:$port/" CHROMIUM="$chromium" \
  node --test --test-reporter=spec tests/e2e/gltf.test.mjs
