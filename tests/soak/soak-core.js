// The soak schedule, shared by the Node runner (node.mjs) and the browser page (page.js): a run
// of reconstructions of one photo, each followed by edits with varying expression / jaw /
// eyelid changes, every result checked, and the pass / fail rule over the memory samples the
// runner takes every `interval` calls. Plain ES module, no Node or DOM APIs.
//
// Every result is checked against the first one made from the same input: reconstructions
// cycle through VARIANTS (box, seed) and edits through EDIT_PERIOD changes, so on the CPU
// backend (deterministic) the n-th repeat must give bit-identical parameters and pictures; a
// state that drifted or leaked into later calls shows up as a mismatch, not only as memory.

/** The run's size at `scale` (1: 200 reconstructions x 10 edits, memory every 100 calls).
 * `leak` plants a leak that the verdict must catch: "js" keeps every result, "wasm" takes 256
 * bytes of the wasm heap a call and never gives them back; "" (none) by default. */
export function plan(scale = 1, leak = "") {
  if (!(scale > 0 && scale <= 10)) throw new Error(`SMIRK_SOAK_SCALE: expected a number in (0, 10], got ${scale}`);
  if (!["", "js", "wasm"].includes(leak)) throw new Error(`SMIRK_SOAK_LEAK: expected js or wasm, got ${leak}`);
  const reconstructions = Math.max(4, Math.round(200 * scale));
  const editsPerReconstruction = 10;
  const interval = Math.max(10, Math.round(100 * scale));
  return {
    scale,
    reconstructions,
    editsPerReconstruction,
    calls: reconstructions * (1 + editsPerReconstruction),
    interval,
    // The reference sample of the flatness rule: after the allocator's warm-up (call 200 at
    // scale 1).
    baseline: 2 * interval,
    // Largest growth of the JS heap after a full collection, from the baseline to the end, in
    // bytes: about twice the most seen, which is V8's code for functions tiering up (a fixed
    // amount, whatever the run's length; docs/soak.md); 262 bytes a call at scale 1.
    heapTolerance: 512 * 1024,
    // Largest growth of the ArrayBuffer backing stores after a full collection: on the open
    // default a reconstruction holds 1.0 MB of them and an edit's result 0.47 MB, so two kept
    // results exceed it, and so do 2,000 calls keeping 512 bytes each.
    buffersTolerance: 2 ** 20,
    // Largest shrink of the wasm heap's free space (freeWasmBytes) from the baseline to the
    // end: below 2 bytes a call at scale 1.
    wasmFreeTolerance: 4096,
    leak,
  };
}

/** Reconstruction inputs, cycled: [box or null, seed]. The photo is test_image2.png, 256 px. */
const VARIANTS = [
  [null, 0],
  [[30, 20, 192, 216], 1],
  [[40, 30, 176, 196], 2],
  [null, 3],
];

/** Edits repeat their changes every EDIT_PERIOD (a multiple of the edits of VARIANTS.length
 * reconstructions, so the same changes meet the same reconstruction input). */
const EDIT_PERIOD = 40;

/** A small deterministic generator (mulberry32). */
function random(seed) {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}

/** The changes of the edit with key `k` (0 .. EDIT_PERIOD-1), for `n` expression components,
 * in the forms the package takes: `jaw: number`, `"expression.i": number`, `eyelid: array`,
 * and every fifth a whole `expression` array. */
export function changesOf(k, n) {
  const r = random(1000 + k);
  const index = (k * 7) % n;
  const value = (r() - 0.5) * 3;
  const changes = { jaw: 0.35 * r(), [`expression.${index}`]: value, eyelid: [r(), r()] };
  if (k % 5 === 4) {
    const expression = Array.from({ length: n }, () => (r() - 0.5) * 1.5);
    expression[index] = value;
    delete changes[`expression.${index}`];
    changes.expression = expression;
  }
  return { changes, index, value, photo: k % 4 !== 3, seed: k % 3 };
}

/** FNV-1a over bytes (a picture's fingerprint). */
function hash(bytes) {
  let h = 2166136261;
  for (let i = 0; i < bytes.length; i++) h = Math.imul(h ^ bytes[i], 16777619);
  return h >>> 0;
}

function paramsKey(params) {
  return Object.keys(params)
    .sort()
    .map((k) => `${k}:${Array.from(params[k]).join(",")}`)
    .join(";");
}

/** `got` (f32) is `asked` (f64) to within one f32 step: the core parses the changes' JSON with
 * serde_json, whose default number parsing is not always correctly rounded, so a value on a
 * tie between two f32s can land on either. */
function near(got, asked) {
  return Math.abs(got - asked) <= Math.abs(asked) * 2 ** -23;
}

function fail(what) {
  throw new Error(`soak: ${what}`);
}

/**
 * The soak over `smirk` (a loaded Smirk) and `photo` (passed to every reconstruction as it is;
 * `wasm`: the wasm module's exports, for the planted "wasm" leak only). `run(n)` makes the
 * next n calls; `stats()` the timings.
 */
export function createSoak(smirk, photo, p, wasm = null) {
  const size = smirk.imageSize;
  const firstRec = new Map(); // variant -> fingerprint
  const firstEdit = new Map(); // edit key -> fingerprint
  const times = { reconstruct: [], edit: [] };
  const kept = []; // p.leak "js" only
  let calls = 0;
  let recIndex = 0;
  let editInRec = 0;
  let rec = null;

  async function reconstruct() {
    const v = recIndex % VARIANTS.length;
    const [box, seed] = VARIANTS[v];
    const t = performance.now();
    rec = await smirk.reconstruct(photo, box ? { box, seed } : { seed });
    times.reconstruct.push(performance.now() - t);
    if (p.leak === "js") kept.push(rec);
    const finite = Object.values(rec.params).every((a) => a.every(Number.isFinite));
    if (!finite) fail(`reconstruction ${recIndex}: non-finite parameters`);
    const print = `${paramsKey(rec.params)}|${hash(rec.render.data)}|${hash(rec.overlay.data)}`;
    if (!firstRec.has(v)) firstRec.set(v, print);
    else if (firstRec.get(v) !== print) fail(`reconstruction ${recIndex} differs from the first of its input (variant ${v})`);
    recIndex++;
    editInRec = 0;
  }

  async function edit() {
    const i = (recIndex - 1) * p.editsPerReconstruction + editInRec;
    const k = i % EDIT_PERIOD;
    const { changes, index, value, photo: wantPhoto, seed } = changesOf(k, rec.params.expression.length);
    const t = performance.now();
    const e = await smirk.edit(rec, changes, { photo: wantPhoto, seed });
    times.edit.push(performance.now() - t);
    if (p.leak === "js") kept.push(e);
    if (!near(e.params.jaw[0], changes.jaw)) fail(`edit ${i}: jaw ${e.params.jaw[0]}, asked ${changes.jaw}`);
    if (!near(e.params.expression[index], value)) fail(`edit ${i}: expression.${index} ${e.params.expression[index]}, asked ${value}`);
    if (e.params.eyelid.some((x, j) => !near(x, changes.eyelid[j]))) fail(`edit ${i}: eyelid ${Array.from(e.params.eyelid)}`);
    if (!!e.photo !== wantPhoto) fail(`edit ${i}: photo ${e.photo ? "given" : "missing"}, asked ${wantPhoto}`);
    if (e.synth.data.length !== size * size * 4) fail(`edit ${i}: synth of ${e.synth.data.length} bytes`);
    const print = `${recIndex % VARIANTS.length}|${paramsKey(e.params)}|${hash(e.synth.data)}|${e.photo ? hash(e.photo.data) : "-"}`;
    if (!firstEdit.has(k)) firstEdit.set(k, print);
    else if (firstEdit.get(k) !== print) fail(`edit ${i} differs from the first with its input (key ${k})`);
    editInRec++;
  }

  return {
    plan: p,
    get calls() {
      return calls;
    },
    /** The next `n` calls (fewer at the end); resolves to the count so far. */
    async run(n) {
      const end = Math.min(p.calls, calls + n);
      while (calls < end) {
        if (rec === null || editInRec === p.editsPerReconstruction) await reconstruct();
        else await edit();
        if (p.leak === "wasm") wasm.__wbindgen_malloc(256, 1);
        calls++;
      }
      return calls;
    },
    stats() {
      return { reconstruct: summary(times.reconstruct), edit: summary(times.edit) };
    },
  };
}

/** Mean, median and 95th percentile in milliseconds, over all calls and past the first 10%. */
function summary(ms) {
  const of = (xs) => {
    const s = [...xs].sort((a, b) => a - b);
    const at = (q) => s[Math.min(s.length - 1, Math.floor(q * s.length))];
    const round = (x) => Math.round(x * 10) / 10;
    return { n: s.length, mean: round(s.reduce((a, b) => a + b, 0) / s.length), median: round(at(0.5)), p95: round(at(0.95)) };
  };
  return { all: of(ms), steady: of(ms.slice(Math.floor(ms.length / 10))) };
}

/** The probe's block: the wasm heap's free space is counted in blocks of this many bytes,
 * small so that the holes between live allocations count too (a small leak fills those
 * first, before the memory grows). */
export const FREE_BLOCK = 64;

/**
 * Bytes the wasm allocator can still hand out without growing the memory: FREE_BLOCK blocks
 * taken with wasm-bindgen's own allocator export (`exports.__wbindgen_malloc`; `exports` is what
 * the module's init() resolves to) until the memory has to grow, then given back. The memory's
 * size is only the allocator's high-water mark; this is what is in use below it. It grows the
 * memory one step, for good: call it after the last sample.
 */
export function freeWasmBytes(exports) {
  const size = exports.memory.buffer.byteLength;
  const taken = [];
  while (exports.memory.buffer.byteLength === size) taken.push(exports.__wbindgen_malloc(FREE_BLOCK, 1));
  for (const ptr of taken) exports.__wbindgen_free(ptr, FREE_BLOCK, 1);
  return (taken.length - 1) * FREE_BLOCK; // the last block is the one that made it grow
}

/** The CSV columns; a sample is an object with these keys. */
export const COLUMNS = ["calls", "kind", "wasm_bytes", "heap_bytes", "rss_bytes", "buffers_bytes", "seconds"];

/**
 * The verdict over the samples (COLUMNS; kind "live", or "gc" right after a full collection):
 *  - the wasm memory of every sample from the baseline on equals the baseline's (it never
 *    shrinks, so any growth shows);
 *  - after a full collection, the JS heap at the end is at most `heapTolerance` bytes above
 *    the one at the baseline, and the ArrayBuffer backing stores (typed arrays, kept outside the JS
 *    heap) at most `buffersTolerance` bytes above.
 *  - with `free` ({baseline, end}: freeWasmBytes after that many calls, the baseline's in a
 *    fresh run of its own, the CPU backend allocating the same way every run), the wasm heap
 *    in use at the end exceeds the baseline's by at most `wasmFreeTolerance` bytes.
 * RSS is reported, not judged (the allocators keep freed pages). Returns {pass, lines}.
 */
export function verdict(samples, p, free = null) {
  const lines = [];
  let pass = true;
  const at = (calls, kind) => samples.find((s) => s.calls === calls && s.kind === kind);
  const base = at(p.baseline, "live");
  const baseGc = at(p.baseline, "gc");
  const endGc = at(p.calls, "gc");
  if (!base || !baseGc || !endGc) {
    return { pass: false, lines: [`FAIL incomplete: ${samples.length} samples, the last at call ${samples.at(-1)?.calls}`] };
  }
  const mb = (b) => (b / 2 ** 20).toFixed(2);
  const judge = (ok, line) => {
    pass &&= ok;
    lines.push(`${ok ? "ok  " : "FAIL"} ${line}`);
  };
  const grown = samples.filter((s) => s.calls >= p.baseline && s.wasm_bytes !== base.wasm_bytes);
  judge(
    grown.length === 0,
    grown.length === 0
      ? `wasm memory: ${mb(base.wasm_bytes)} MiB at every sample from call ${p.baseline} to ${p.calls} (${mb(samples[0].wasm_bytes)} MiB after load)`
      : `wasm memory: ${mb(base.wasm_bytes)} MiB at call ${p.baseline}, then ${grown.map((s) => `${mb(s.wasm_bytes)} MiB at ${s.calls}`).join(", ")}`,
  );
  const growth = endGc.heap_bytes - baseGc.heap_bytes;
  const kib = (b) => `${b >= 0 ? "+" : ""}${(b / 1024).toFixed(0)} KiB`;
  const percent = ((100 * growth) / baseGc.heap_bytes).toFixed(1);
  judge(
    growth <= p.heapTolerance,
    `JS heap after a full GC: ${mb(baseGc.heap_bytes)} MiB at call ${p.baseline}, ${mb(endGc.heap_bytes)} MiB at ${p.calls} (${kib(growth)}, ${percent}%; limit ${kib(p.heapTolerance)})`,
  );
  const more = endGc.buffers_bytes - baseGc.buffers_bytes;
  judge(
    more <= p.buffersTolerance,
    `ArrayBuffers after a full GC: ${mb(baseGc.buffers_bytes)} MiB at call ${p.baseline}, ${mb(endGc.buffers_bytes)} MiB at ${p.calls} (limit +${mb(p.buffersTolerance)} MiB)`,
  );
  if (free) {
    const less = free.baseline - free.end;
    judge(
      less <= p.wasmFreeTolerance,
      `wasm heap free below its size: ${mb(free.baseline)} MiB at call ${p.baseline} (a fresh run), ${mb(free.end)} MiB at ${p.calls} (${less} bytes less, limit ${p.wasmFreeTolerance})`,
    );
  }
  const rss = samples.filter((s) => s.kind === "live" && s.calls >= p.baseline).map((s) => s.rss_bytes);
  lines.push(`info RSS from call ${p.baseline}: ${mb(Math.min(...rss))}-${mb(Math.max(...rss))} MiB; after the GC at ${p.baseline} ${mb(baseGc.rss_bytes)} MiB, at ${p.calls} ${mb(endGc.rss_bytes)} MiB`);
  return { pass, lines };
}

/** A sample as one line of a runner's output. */
export function progress(s) {
  const mb = (b, digits = 1) => (b / 2 ** 20).toFixed(digits);
  const calls = String(s.calls).padStart(5);
  return `${calls} calls ${s.seconds.toFixed(1).padStart(7)} s  wasm ${mb(s.wasm_bytes)} MiB  heap ${mb(s.heap_bytes)} MiB  rss ${mb(s.rss_bytes, 0)} MiB`;
}

/** The samples as CSV. */
export function toCsv(samples) {
  const cell = (s, c) => (c === "seconds" ? s[c].toFixed(3) : s[c]);
  return [COLUMNS.join(","), ...samples.map((s) => COLUMNS.map((c) => cell(s, c)).join(","))].join("\n") + "\n";
}

/** CSV text back to samples (numbers where they are). */
export function fromCsv(text) {
  const [head, ...rows] = text.trim().split("\n");
  const cols = head.split(",");
  return rows.map((r) => Object.fromEntries(r.split(",").map((v, i) => [cols[i], cols[i] === "kind" ? v : Number(v)])));
}
