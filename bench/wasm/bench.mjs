// Side-by-side timing in Node, batch 1, 224x224: the smirk-wasm package (../../pkg, burn's
// CPU backend compiled to wasm32) against onnxruntime-web's wasm backend (numThreads = 1) on
// the same networks. One process per measurement, so `peak_rss_mb` (process.resourceUsage's
// maxRSS: runtime, weights and buffers) is that side's alone. Ends with one JSON line in the
// shape of `smirk bench`.
//
//   node bench.mjs ort --model generator_released.onnx --component translator --iters 5
//   node bench.mjs smirk --bundle released.bundle --image photo.png --landmarks face.json \
//       --mode reconstruct|edit --iters 5 [--pkg DIR] [--mirror 1] [--views N] [--warm-up 1]
//
// ours: one iteration is `reconstruct` (crop, encoder, FLAME + render, and with a translator
// mask + translator) or `edit` (FLAME + render, mask, translator); the per-stage times are the
// library's own (`timings`), so "encoder" and "translator" are those networks' calls inside the
// pipeline: input tensor in, forward, output read back — the same span as an ort `run`.

import { readFileSync } from "node:fs";
import { pathToFileURL } from "node:url";
import { performance } from "node:perf_hooks";

function parseArgs(argv) {
  const [side, ...rest] = argv;
  const opts = { iters: 10, warmup: 1 };
  for (let i = 0; i < rest.length; i += 2) {
    const k = rest[i];
    const v = rest[i + 1];
    if (!k.startsWith("--") || v === undefined) throw new Error(`bad argument ${k}`);
    opts[k.slice(2)] = v;
  }
  opts.iters = Number(opts.iters);
  opts.warmup = Number(opts.warmup);
  if (!(opts.iters >= 1) || !(opts.warmup >= 0)) throw new Error("--iters >= 1, --warmup >= 0");
  if (side !== "ort" && side !== "smirk") throw new Error("first argument: ort or smirk");
  return { side, opts };
}

const median = (v) => {
  const s = [...v].sort((a, b) => a - b);
  const n = s.length;
  return n % 2 ? s[(n - 1) / 2] : 0.5 * (s[n / 2 - 1] + s[n / 2]);
};
const round = (v) => Math.round(v * 1000) / 1000;
const peakRssMb = () => round(process.resourceUsage().maxRSS / 1024);
const mib = (b) => round(b / 2 ** 20);

/** Where the memory is at one point: the process (rss, V8 heap, array buffers outside the
 * heap) and, given the wasm exports, the wasm linear memory (which only grows: its size is
 * the allocator's high-water mark). Printed to stderr and kept for the JSON line. */
const memory = [];
function snapshot(label, wasm) {
  const u = process.memoryUsage();
  const s = {
    at: label,
    rss_mb: mib(u.rss),
    peak_rss_mb: peakRssMb(),
    heap_mb: mib(u.heapUsed),
    array_buffers_mb: mib(u.arrayBuffers),
  };
  if (wasm?.memory) s.wasm_memory_mb = mib(wasm.memory.buffer.byteLength);
  console.error(`memory ${JSON.stringify(s)}`);
  memory.push(s);
}

/** Call `f` once (first), `warmup` more times, then `iters` timed; f returns stage times. */
async function measure(label, { iters, warmup }, f) {
  let t = performance.now();
  const firstStages = await f();
  const first = performance.now() - t;
  console.error(`${label}: first call ${first.toFixed(1)} ms`);
  for (let i = 0; i < warmup; i++) await f();
  const times = [];
  const stages = {};
  let last = performance.now();
  for (let i = 0; i < iters; i++) {
    t = performance.now();
    const s = await f();
    times.push(performance.now() - t);
    for (const [k, v] of Object.entries(s ?? {})) (stages[k] ??= []).push(v);
    if (performance.now() - last >= 1000 || i + 1 === iters) {
      console.error(`${label}: ${i + 1}/${iters} median ${median(times).toFixed(1)} ms`);
      last = performance.now();
    }
  }
  return { first, firstStages, times, stages };
}

function report(component, backend, opts, m, extra = {}) {
  const out = {
    component,
    median_ms: round(median(m.times)),
    min_ms: round(Math.min(...m.times)),
    mean_ms: round(m.times.reduce((a, b) => a + b, 0) / m.times.length),
    batch: 1,
    resolution: 224,
    backend,
    threads: 1,
    iters: opts.iters,
    warmup: opts.warmup,
    first_ms: round(m.first),
  };
  if (Object.keys(m.stages).length) {
    out.stages_median_ms = Object.fromEntries(
      Object.entries(m.stages).map(([k, v]) => [k, round(median(v))]),
    );
    out.stages_first_ms = Object.fromEntries(
      Object.entries(m.firstStages ?? {}).map(([k, v]) => [k, round(v)]),
    );
  }
  Object.assign(out, extra, { peak_rss_mb: peakRssMb(), node: process.version, memory });
  console.log(JSON.stringify(out));
}

async function ortSide(opts) {
  const ort = await import("onnxruntime-web");
  ort.env.wasm.numThreads = 1;
  ort.env.wasm.proxy = false;
  snapshot("start");
  const t = performance.now();
  const session = await ort.InferenceSession.create(readFileSync(opts.model), {
    executionProviders: ["wasm"],
    graphOptimizationLevel: "all",
  });
  const loadMs = performance.now() - t;
  snapshot("loaded");
  const name = session.inputNames[0];
  const channels = Number(opts.channels ?? (opts.component === "encoder" ? 3 : 6));
  const n = channels * 224 * 224;
  const x = new Float32Array(n);
  let s = 12345;
  for (let i = 0; i < n; i++) {
    s = (s * 1103515245 + 12345) >>> 0;
    x[i] = s / 2 ** 32;
  }
  const feed = { [name]: new ort.Tensor("float32", x, [1, channels, 224, 224]) };
  const m = await measure(opts.component, opts, async () => {
    const out = await session.run(feed);
    for (const v of Object.values(out)) v.dispose?.();
  });
  snapshot("timed");
  report(opts.component, `onnxruntime-web ${ort.env.versions?.web ?? ""} (wasm EP)`, opts, m, {
    load_ms: round(loadMs),
  });
}

async function smirkSide(opts) {
  // --pkg DIR: another build of the package (e.g. a SIMD128 one), default ../../pkg.
  const pkg = opts.pkg ? pathToFileURL(`${opts.pkg}/index.js`) : new URL("../../pkg/index.js", import.meta.url);
  const { Smirk } = await import(pkg.href);
  // The wasm exports (for the linear memory's size): the same module index.js imports, whose
  // init() returns the started instance's exports.
  const glue = await import(new URL("wasm/smirk.js", pkg).href);
  snapshot("start");
  const t = performance.now();
  // A Buffer is a Uint8Array: no copy, and none kept here (as the ort side's model bytes).
  const smirk = await Smirk.load(readFileSync(opts.bundle));
  const loadMs = performance.now() - t;
  // --mirror 1: mirror averaging (the encoder reads the mirrored crop too).
  if (opts.mirror === "1") smirk.mirrorAverage = true;
  // --views N: test-time views (the encoder reads N crops).
  if (opts.views) smirk.views = Number(opts.views);
  const wasm = await glue.default();
  snapshot("loaded", wasm);
  // --warm-up 1: smirk.warmUp() after loading (its time in `warm_up_ms`; not in the "loaded"
  // memory snapshot), before the first call.
  const warmUpMs = opts["warm-up"] === "1" ? await smirk.warmUp() : null;
  const image = new Uint8Array(readFileSync(opts.image));
  const landmarks = opts.landmarks
    ? Float32Array.from(JSON.parse(readFileSync(opts.landmarks, "utf8")).flat())
    : undefined;
  const mode = opts.mode ?? "reconstruct";
  let m;
  if (mode === "reconstruct") {
    m = await measure("reconstruct", opts, async () => (await smirk.reconstruct(image, { landmarks })).timings);
  } else if (mode === "edit") {
    const rec = await smirk.reconstruct(image, { landmarks });
    snapshot("reconstructed", wasm);
    m = await measure("edit", opts, async () => (await smirk.edit(rec, { jaw: 0.3 })).timings);
  } else {
    throw new Error("--mode reconstruct or edit");
  }
  snapshot("timed", wasm);
  report(`pipeline:${mode}`, `smirk-wasm (burn flex, wasm32${opts.pkg ? `, ${opts.pkg}` : ""})`, opts, m, {
    load_ms: round(loadMs),
    landmarks: landmarks !== undefined,
    mirror_average: smirk.mirrorAverage,
    views: smirk.views,
    ...(warmUpMs === null ? {} : { warm_up_ms: round(warmUpMs) }),
  });
}

const { side, opts } = parseArgs(process.argv.slice(2));
try {
  await (side === "ort" ? ortSide(opts) : smirkSide(opts));
} catch (e) {
  console.error(`error: ${e.message ?? e}`);
  process.exit(1);
}
