#!/usr/bin/env bash
# The browser demo in one command: builds what www/ needs (scripts/build-www.sh: the wasm
# package, MediaPipe vendored from npm, the default bundle) and serves www/ on
# http://localhost:8080 (PORT=... to change). Works offline once built.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/build-www.sh
port="${PORT:-8080}"
echo "serving www/ on http://localhost:$port/ (Ctrl-C to stop)"
cd www
exec python3 -m http.server "$port" --bind "${BIND:-127.0.0.1}"
