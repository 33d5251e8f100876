#!/usr/bin/env bash
# The npm package as its users take it: `npm pack` in pkg/ (its prepack builds what is missing),
# the tarball's contents checked, then
#   1. a Node project in a temporary folder (tests/package/) installs the tarball, type-checks
#      usage.ts (every public function and option) with `tsc --strict` against the installed
#      index.d.ts, and runs it against the installed package;
#   2. examples/web-app (Vite, from the npm registry) installs the same tarball, builds for
#      production, and tests/e2e/web-app.test.mjs opens the built app in Debian's chromium and
#      reconstructs and edits a photo through it.
# Needs what scripts/test-e2e.sh needs (chromium, tests/e2e's playwright-core) and ../shared.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
export SMIRK_SHARED="${SMIRK_SHARED:-$(cd .. && pwd)/shared}"
photo="$SMIRK_SHARED/assets/smirk/samples/test_image2.png"
npm_quiet=(--no-audit --no-fund --loglevel=error)

echo "== npm pack" >&2
rm -rf out/pack && mkdir -p out/pack
(cd pkg && npm pack --pack-destination ../out/pack >/dev/null)
tgz="$root/$(ls out/pack/smirk-wasm-*.tgz)"
listing=$(tar tzf "$tgz")
for f in index.js images.js index.d.ts README.md LICENSE-MIT LICENSE-APACHE wasm/smirk.js wasm/smirk_bg.wasm \
  wasm-webgpu/smirk.js wasm-webgpu/smirk_bg.wasm models/smirk-open.bundle; do
  grep -qx "package/$f" <<<"$listing" || { echo "error: the tarball lacks $f" >&2; exit 1; }
done
echo "$(basename "$tgz"): $(du -h "$tgz" | cut -f1), $(wc -l <<<"$listing") files" >&2

echo "== a Node project installs it: tsc --strict over usage.ts, then runs it" >&2
node_dir=$(mktemp -d)
trap 'rm -rf "$node_dir"' EXIT
cp tests/package/{package.json,package-lock.json,tsconfig.json,usage.ts} "$node_dir/"
(
  cd "$node_dir"
  npm ci "${npm_quiet[@]}"
  npm install --no-save "${npm_quiet[@]}" "$tgz"
  npx tsc -p .
  node out/usage.js "$photo"
)

echo "== examples/web-app: Vite production build over the tarball, in chromium" >&2
(
  cd examples/web-app
  npm ci "${npm_quiet[@]}"
  npm install --no-save "${npm_quiet[@]}" "$tgz"
  rm -rf dist
  npx vite build --logLevel warn
)
[[ -d tests/e2e/node_modules/playwright-core ]] || (cd tests/e2e && npm ci "${npm_quiet[@]}")
port="${SMIRK_WEB_APP_PORT:-8182}"
mkdir -p tests/e2e/artifacts
python3 -m http.server "$port" --bind 127.0.0.1 --directory examples/web-app/dist >tests/e2e/artifacts/web-app-server.log 2>&1 &
server=$!
trap 'kill "$server" 2>/dev/null || true; rm -rf "$node_dir"' EXIT
for _ in $(seq 50); do
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then break; fi
  sleep 0.2
done
SMIRK_WEB_APP_URL="http://127.0.0.1:$port/" node --test --test-reporter=spec tests/e2e/web-app.test.mjs
