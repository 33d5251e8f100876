#!/usr/bin/env bash
# Soak test of the npm package (pkg/): on the open default bundle and the CPU backend, 200
# reconstructions of one photo with 10 edits each (2,200 calls), in Node and in Debian's
# chromium (playwright-core from tests/e2e, never a downloaded browser), every result checked
# against the first of its input; the wasm memory, the JS heap, the ArrayBuffers and the RSS
# sampled every 100 calls and after a full GC at call 0, 200 and the end. Fails on any error or
# when the memory is not flat (tests/soak/soak-core.js's verdict; docs/soak.md says what flat
# means and shows the curves).
#   SMIRK_SOAK_SCALE=0.1       a tenth of the run (20 reconstructions, 200 edits; for CI)
#   SMIRK_SOAK_OUT=DIR         where the CSVs, summaries and soak.svg go (default docs/soak at
#                              scale 1, else target/soak)
#   SMIRK_SOAK_RUNTIMES="node" which runs (default "node chromium")
#   SMIRK_SOAK_LEAK=js|wasm    plant a leak (every result kept / 256 wasm bytes a call): the
#                              verdict must fail
# Builds pkg/ (scripts/build-pkg.sh) when its wasm or the default bundle is missing, runs
# npm ci in tests/e2e when playwright-core is missing; reads the photo from ../shared (or
# $SMIRK_SHARED).
set -euo pipefail
cd "$(dirname "$0")/.."
export SMIRK_SHARED="${SMIRK_SHARED:-$(cd .. && pwd)/shared}"
export SMIRK_SOAK_SCALE="${SMIRK_SOAK_SCALE:-1}"
if [[ "$SMIRK_SOAK_SCALE" == 1 ]]; then default_out=docs/soak; else default_out=target/soak; fi
export SMIRK_SOAK_OUT="${SMIRK_SOAK_OUT:-$PWD/$default_out}"
runtimes="${SMIRK_SOAK_RUNTIMES:-node chromium}"
export CHROMIUM="${CHROMIUM:-/usr/bin/chromium}"

if [[ ! -f pkg/wasm/smirk_bg.wasm || ! -f pkg/models/smirk-open.bundle ]]; then
  bash scripts/build-pkg.sh
fi
mkdir -p "$SMIRK_SOAK_OUT"
status=0

if [[ " $runtimes " == *" node "* ]]; then
  echo "== soak in Node (scale $SMIRK_SOAK_SCALE)"
  node --expose-gc tests/soak/node.mjs || status=1
fi

if [[ " $runtimes " == *" chromium "* ]]; then
  echo "== soak in chromium (scale $SMIRK_SOAK_SCALE)"
  if [[ ! -x "$CHROMIUM" ]]; then
    echo "error: $CHROMIUM is missing; install Debian's chromium (apt-get install chromium)" >&2
    exit 1
  fi
  if [[ ! -d tests/e2e/node_modules/playwright-core ]]; then
    (cd tests/e2e && npm ci --no-audit --no-fund --loglevel=error)
  fi
  port="${SMIRK_SOAK_PORT:-8765}"
  log="$(mktemp)"
  python3 -m http.server "$port" --bind 127.0.0.1 --directory . >"$log" 2>&1 &
  server=$!
  trap 'kill "$server" 2>/dev/null || true' EXIT
  for _ in $(seq 50); do
    if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then break; fi
    sleep 0.2
  done
  if ! SMIRK_SOAK_URL="http://127.0.0.1:$port/" node tests/soak/chromium.mjs; then
    status=1
    echo "-- the server's log:" >&2
    tail -n 20 "$log" >&2
  fi
  kill "$server" 2>/dev/null || true
  rm -f "$log"
fi

node tests/soak/chart.mjs "$SMIRK_SOAK_OUT"
exit "$status"
