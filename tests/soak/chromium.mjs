// The soak in Debian's chromium, driven by playwright-core (tests/e2e's copy; no browser
// download): the page tests/soak/index.html runs the schedule of soak-core.js through the
// package on the CPU backend, `interval` calls at a time, and between batches this driver
// samples the memory from outside: the wasm memory's size (from the page), the JS heap
// (CDP Runtime.getHeapUsage: usedSize, and backingStorageSize for the ArrayBuffers), the
// renderer's RSS (/proc/<pid>/status of the renderer process with the most resident memory,
// from CDP SystemInfo.getProcessInfo), and again after CDP HeapProfiler.collectGarbage at call
// 0, at the baseline and at the end; then the wasm heap's free space (freeWasmBytes), at the
// end and in the reloaded page after the baseline's calls. Expects the repository served at
// $SMIRK_SOAK_URL (scripts/soak.sh starts python3 -m http.server); the photo is served to the
// page by a playwright route. Writes chromium.csv and chromium.json to $SMIRK_SOAK_OUT (default
// target/soak); exits 1 on an error or when the memory is not flat.

import { mkdirSync, readFileSync, writeFileSync } from "node:fs";
import { createRequire } from "node:module";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { plan, progress, toCsv, verdict } from "./soak-core.js";

const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, "../..");
const { chromium } = createRequire(path.join(repo, "tests/e2e/package.json"))("playwright-core");
const shared = process.env.SMIRK_SHARED || path.resolve(repo, "../shared");
const out = process.env.SMIRK_SOAK_OUT || path.join(repo, "target/soak");
const base = process.env.SMIRK_SOAK_URL || "http://127.0.0.1:8765/";
const executablePath = process.env.CHROMIUM || "/usr/bin/chromium";
const leak = process.env.SMIRK_SOAK_LEAK ?? "";
const p = plan(Number(process.env.SMIRK_SOAK_SCALE || 1), leak);
const PHOTO = path.join(shared, "assets/smirk/samples/test_image2.png");

const browser = await chromium.launch({
  executablePath,
  args: [
    "--no-sandbox",
    "--disable-gpu",
    "--enable-precise-memory-info",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
  ],
});
const page = await browser.newPage();
page.on("pageerror", (e) => console.error(`page error: ${e.message}`));
page.on("console", (m) => ["error", "warning"].includes(m.type()) && console.error(`page ${m.type()}: ${m.text()}`));
await page.route("**/__soak/photo.png", (route) => route.fulfill({ path: PHOTO, contentType: "image/png" }));
const cdp = await page.context().newCDPSession(page);
const browserCdp = await browser.newBrowserCDPSession();

/** Resident memory of a process in bytes (0 when unreadable). */
function rssOf(pid) {
  try {
    const m = /VmRSS:\s+(\d+) kB/.exec(readFileSync(`/proc/${pid}/status`, "utf8"));
    return m ? Number(m[1]) * 1024 : 0;
  } catch {
    return 0;
  }
}

/** The page's renderer: the renderer process holding the most memory (it has the wasm). */
async function rendererRss() {
  const { processInfo } = await browserCdp.send("SystemInfo.getProcessInfo");
  return Math.max(0, ...processInfo.filter((q) => q.type === "renderer").map((q) => rssOf(q.id)));
}

async function fullGc() {
  await cdp.send("HeapProfiler.collectGarbage");
  await page.evaluate(() => new Promise((r) => setTimeout(r, 0))); // finalizers, then again
  await cdp.send("HeapProfiler.collectGarbage");
}

const samples = [];
let t0 = performance.now();
let calls = 0;

async function sample(kind) {
  const heap = await cdp.send("Runtime.getHeapUsage");
  const s = {
    calls,
    kind,
    wasm_bytes: await page.evaluate(() => window.soak.wasmBytes()),
    heap_bytes: heap.usedSize,
    rss_bytes: await rendererRss(),
    buffers_bytes: heap.backingStorageSize ?? 0,
    seconds: (performance.now() - t0) / 1000,
  };
  samples.push(s);
  return s;
}

/** The page, loaded afresh, and the model in it. */
async function open() {
  await page.goto(new URL("tests/soak/index.html", base).href);
  await page.waitForFunction(() => document.body.dataset.ready === "1", null, { timeout: 60000 });
  return page.evaluate(([scale, leak]) => window.soak.start(scale, leak, "/__soak/photo.png"), [p.scale, leak]);
}

let error = null;
let started = null;
let stats = null;
let free = null;
try {
  started = await open();
  console.log(`chromium ${browser.version()}: ${p.reconstructions} reconstructions x ${p.editsPerReconstruction} edits = ${p.calls} calls, load ${started.loadMs.toFixed(0)} ms (${started.backend})`);
  await sample("live");
  await fullGc();
  await sample("gc");
  t0 = performance.now();
  samples.forEach((s) => (s.seconds = 0));
  while (calls < p.calls) {
    ({ calls } = await page.evaluate((n) => window.soak.run(n), p.interval));
    const s = await sample("live");
    console.log(progress(s));
    if (calls === p.baseline || calls === p.calls) {
      await fullGc();
      await sample("gc");
    }
  }
  stats = await page.evaluate(() => window.soak.stats());
  free = { end: await page.evaluate(() => window.soak.freeWasmBytes()) };
  await page.evaluate(() => window.soak.free());
  // The baseline's free space: a fresh page, stopped there.
  await open();
  await page.evaluate((n) => window.soak.run(n), p.baseline);
  await fullGc();
  free.baseline = await page.evaluate(() => window.soak.freeWasmBytes());
  await page.evaluate(() => window.soak.free());
} catch (e) {
  error = e;
  console.error(`error at call ${calls}: ${e?.message ?? e}`);
}
const version = browser.version();
await browser.close();

const v = error ? { pass: false, lines: [`FAIL error at call ${calls}: ${error.message.split("\n")[0]}`] } : verdict(samples, p, free);
for (const line of v.lines) console.log(line);
if (stats) console.log(`reconstruct ${JSON.stringify(stats.reconstruct.steady)} ms, edit ${JSON.stringify(stats.edit.steady)} ms (past the first 10%)`);
mkdirSync(out, { recursive: true });
writeFileSync(path.join(out, "chromium.csv"), toCsv(samples));
const machine = { runtime: `chromium ${version}`, cpu: os.cpus()[0]?.model, cores: os.cpus().length, loadAverage: os.loadavg().map((x) => Math.round(x * 100) / 100), loadMs: started && Math.round(started.loadMs) };
writeFileSync(path.join(out, "chromium.json"), JSON.stringify({ machine, plan: p, pass: v.pass, verdict: v.lines, wasm_free_bytes: free, timings_ms: stats }, null, 2) + "\n");
process.exit(v.pass ? 0 : 1);
