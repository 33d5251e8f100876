// `npm pack` / `npm publish` in pkg/ run this first (package.json's "prepack"): the tarball
// must hold both wasm builds and the open default bundle, which are build outputs, not files
// in git. Missing ones are built with scripts/build-pkg.sh (cold: about 4 minutes for
// wasm-bindgen-cli, 5 for the CPU wasm, 13 for the WebGPU wasm on 2 cores);
// SMIRK_PREPACK_BUILD=0 refuses instead, naming what is missing. A bundle that differs from
// the repository's assets/smirk-open.bundle is refreshed, and the licence texts copied in.

import { execFileSync } from "node:child_process";
import { copyFileSync, existsSync, readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";
import path from "node:path";

const pkg = path.resolve(fileURLToPath(new URL("../pkg/", import.meta.url)));
const repo = path.dirname(pkg);
const needed = ["wasm/smirk.js", "wasm/smirk_bg.wasm", "wasm-webgpu/smirk.js", "wasm-webgpu/smirk_bg.wasm", "models/smirk-open.bundle"];
const missing = () => needed.filter((f) => !existsSync(path.join(pkg, f)));

let gone = missing();
if (gone.length > 0) {
  if (process.env.SMIRK_PREPACK_BUILD === "0") {
    console.error(`error: pkg/ lacks ${gone.join(", ")}: run scripts/build-pkg.sh first (SMIRK_PREPACK_BUILD=0 asked not to build them here)`);
    process.exit(1);
  }
  console.error(`pkg/ lacks ${gone.join(", ")}: building them with scripts/build-pkg.sh (cold: 20+ minutes on 2 cores)`);
  execFileSync("bash", [path.join(repo, "scripts/build-pkg.sh")], { stdio: "inherit", env: { ...process.env, SMIRK_PKG_WEBGPU: "1" } });
  gone = missing();
  if (gone.length > 0) {
    console.error(`error: scripts/build-pkg.sh ran but pkg/ still lacks ${gone.join(", ")}`);
    process.exit(1);
  }
}
// The code's licence texts travel in the tarball (npm packs LICENSE-* files by itself).
for (const f of ["LICENSE-MIT", "LICENSE-APACHE"]) copyFileSync(path.join(repo, f), path.join(pkg, f));
const source = path.join(repo, "assets/smirk-open.bundle");
const shipped = path.join(pkg, "models/smirk-open.bundle");
if (existsSync(source) && !readFileSync(source).equals(readFileSync(shipped))) {
  console.error("pkg/models/smirk-open.bundle differs from assets/smirk-open.bundle: copying the repository's");
  copyFileSync(source, shipped);
}
