// The soak in Node: the package's open default on the CPU backend, the schedule of
// soak-core.js, memory sampled every `interval` calls — the wasm linear memory (the wasm-bindgen
// module's `memory` export, which its init() resolves to once started), process.memoryUsage()'s
// heapUsed, rss and arrayBuffers — and again after a full collection (global.gc, so run with
// --expose-gc) at call 0, at the baseline and at the end. Writes node.csv and node.json to
// $SMIRK_SOAK_OUT (default target/soak); exits 1 on an error or when the memory is not flat
// (soak-core.js's verdict). At the end it also measures the wasm heap's free space
// (freeWasmBytes), and again in a fresh run of itself stopped at the baseline
// (SMIRK_SOAK_PROBE_AT=calls: that run prints {"free": bytes} and exits).
// $SMIRK_SOAK_SCALE sizes the run; SMIRK_SOAK_LEAK=js or wasm plants a leak (soak-core.js's
// plan) to see the verdict fail. scripts/soak.sh runs it.

import { execFileSync } from "node:child_process";
import { mkdirSync, readFileSync, writeFileSync } from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { Smirk } from "../../pkg/index.js";
import init from "../../pkg/wasm/smirk.js";
import { createSoak, freeWasmBytes, plan, progress, toCsv, verdict } from "./soak-core.js";

const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, "../..");
const shared = process.env.SMIRK_SHARED || path.resolve(repo, "../shared");
const out = process.env.SMIRK_SOAK_OUT || path.join(repo, "target/soak");
const p = plan(Number(process.env.SMIRK_SOAK_SCALE || 1), process.env.SMIRK_SOAK_LEAK ?? "");

if (typeof globalThis.gc !== "function") {
  console.error("node.mjs: run with node --expose-gc (the verdict compares heaps after a full GC)");
  process.exit(2);
}

const photo = new Uint8Array(readFileSync(path.join(shared, "assets/smirk/samples/test_image2.png")));
const started = performance.now();
const smirk = await Smirk.load(null, { backend: "cpu" });
const wasm = await init();
const memory = wasm.memory;
const loadMs = performance.now() - started;
const soak = createSoak(smirk, photo, p, wasm);
const samples = [];
let t0 = performance.now();

async function fullGc() {
  globalThis.gc();
  await new Promise((r) => setTimeout(r, 0)); // let finalizers run, then collect what they left
  globalThis.gc();
}

if (process.env.SMIRK_SOAK_PROBE_AT) {
  await soak.run(Number(process.env.SMIRK_SOAK_PROBE_AT));
  await fullGc();
  console.log(JSON.stringify({ calls: soak.calls, free: freeWasmBytes(wasm) }));
  process.exit(0);
}

function sample(kind) {
  const m = process.memoryUsage();
  const s = {
    calls: soak.calls,
    kind,
    wasm_bytes: memory.buffer.byteLength,
    heap_bytes: m.heapUsed,
    rss_bytes: m.rss,
    buffers_bytes: m.arrayBuffers,
    seconds: (performance.now() - t0) / 1000,
  };
  samples.push(s);
  return s;
}

console.log(`node ${process.version}: ${p.reconstructions} reconstructions x ${p.editsPerReconstruction} edits = ${p.calls} calls, load ${loadMs.toFixed(0)} ms`);
let error = null;
try {
  sample("live");
  await fullGc();
  sample("gc");
  t0 = performance.now();
  samples.forEach((s) => (s.seconds = 0));
  while (soak.calls < p.calls) {
    await soak.run(p.interval);
    const s = sample("live");
    console.log(progress(s));
    if (s.calls === p.baseline || s.calls === p.calls) {
      await fullGc();
      sample("gc");
    }
  }
} catch (e) {
  error = e;
  console.error(`error at call ${soak.calls}: ${e?.stack ?? e}`);
}
let free = null;
if (!error) {
  free = { end: freeWasmBytes(wasm) };
  const again = execFileSync(process.execPath, ["--expose-gc", fileURLToPath(import.meta.url)], {
    env: { ...process.env, SMIRK_SOAK_PROBE_AT: String(p.baseline) },
    encoding: "utf8",
  });
  free.baseline = JSON.parse(again.trim().split("\n").at(-1)).free;
}
smirk.free();

const v = error ? { pass: false, lines: [`FAIL error at call ${soak.calls}: ${error.message}`] } : verdict(samples, p, free);
const stats = soak.stats();
for (const line of v.lines) console.log(line);
console.log(`reconstruct ${JSON.stringify(stats.reconstruct.steady)} ms, edit ${JSON.stringify(stats.edit.steady)} ms (past the first 10%)`);
mkdirSync(out, { recursive: true });
writeFileSync(path.join(out, "node.csv"), toCsv(samples));
const machine = { runtime: `node ${process.version}`, cpu: os.cpus()[0]?.model, cores: os.cpus().length, loadAverage: os.loadavg().map((x) => Math.round(x * 100) / 100), loadMs: Math.round(loadMs) };
writeFileSync(path.join(out, "node.json"), JSON.stringify({ machine, plan: p, pass: v.pass, verdict: v.lines, wasm_free_bytes: free, timings_ms: stats }, null, 2) + "\n");
process.exit(v.pass ? 0 : 1);
