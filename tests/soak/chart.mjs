// The soak's curves as one SVG (no dependencies): node.csv and chromium.csv of a results folder
// (argument 1, default docs/soak) drawn against the call count — the wasm memory, the JS heap
// and the ArrayBuffers (lines: live samples; dots: right after a full GC), the RSS, and the
// milliseconds per call of each sampling window. Writes soak.svg there; scripts/soak.sh runs
// it after the soak.

import { existsSync, readFileSync, writeFileSync } from "node:fs";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { fromCsv } from "./soak-core.js";

const repo = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../..");
const dir = path.resolve(process.argv[2] ?? path.join(repo, "docs/soak"));
const RUNS = [
  ["node", "#1f77b4"],
  ["chromium", "#d62728"],
]
  .filter(([name]) => existsSync(path.join(dir, `${name}.csv`)))
  .map(([name, colour]) => ({ name, colour, samples: fromCsv(readFileSync(path.join(dir, `${name}.csv`), "utf8")) }));
if (RUNS.length === 0) throw new Error(`chart: no node.csv or chromium.csv in ${dir}`);

const MiB = 2 ** 20;
/** Milliseconds per call over each window between live samples. */
function perCall(samples) {
  const live = samples.filter((s) => s.kind === "live");
  return live.slice(1).map((s, i) => ({ calls: s.calls, v: (1000 * (s.seconds - live[i].seconds)) / (s.calls - live[i].calls) }));
}
const PANELS = [
  { title: "wasm linear memory (MiB)", line: (ss) => ss.filter((s) => s.kind === "live").map((s) => ({ calls: s.calls, v: s.wasm_bytes / MiB })), zero: true },
  {
    title: "JS heap used (MiB; dots: after a full GC)",
    line: (ss) => ss.filter((s) => s.kind === "live").map((s) => ({ calls: s.calls, v: s.heap_bytes / MiB })),
    dots: (ss) => ss.filter((s) => s.kind === "gc").map((s) => ({ calls: s.calls, v: s.heap_bytes / MiB })),
    zero: true,
  },
  {
    title: "ArrayBuffers: typed arrays, outside the JS heap (MiB; dots: after a full GC)",
    line: (ss) => ss.filter((s) => s.kind === "live").map((s) => ({ calls: s.calls, v: s.buffers_bytes / MiB })),
    dots: (ss) => ss.filter((s) => s.kind === "gc").map((s) => ({ calls: s.calls, v: s.buffers_bytes / MiB })),
    zero: true,
  },
  { title: "RSS (MiB; chromium: the renderer process)", line: (ss) => ss.filter((s) => s.kind === "live").map((s) => ({ calls: s.calls, v: s.rss_bytes / MiB })), zero: true },
  { title: "milliseconds per call, per sampling window", line: perCall, zero: true },
];

const W = 760;
const H = 190;
const M = { left: 62, right: 16, top: 28, bottom: 34 };
const maxCalls = Math.max(...RUNS.flatMap((r) => r.samples.map((s) => s.calls)));

/** A round step for about `n` ticks over [0, max]. */
function step(max, n) {
  const raw = max / n;
  const p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 2.5, 5, 10].map((m) => m * p).find((s) => s >= raw);
}
const fmt = (x) => (Math.abs(x) >= 100 ? x.toFixed(0) : Number(x.toPrecision(3)).toString());

function panel(spec, y0) {
  const series = RUNS.map((r) => ({ ...r, line: spec.line(r.samples), dots: spec.dots?.(r.samples) ?? [] }));
  const values = series.flatMap((s) => [...s.line, ...s.dots].map((q) => q.v));
  const top = Math.max(...values) * 1.12 || 1;
  const bottom = spec.zero ? 0 : Math.min(...values);
  const yStep = step(top - bottom, 4);
  const xStep = step(maxCalls, 8);
  const pw = W - M.left - M.right;
  const ph = H - M.top - M.bottom;
  const x = (c) => M.left + (c / maxCalls) * pw;
  const y = (v) => y0 + M.top + ph - ((v - bottom) / (top - bottom)) * ph;
  const out = [`<text x="${M.left}" y="${y0 + 18}" font-weight="bold">${spec.title}</text>`];
  out.push(`<rect x="${M.left}" y="${y0 + M.top}" width="${pw}" height="${ph}" fill="none" stroke="#999"/>`);
  for (let v = bottom; v <= top + 1e-9; v += yStep) {
    out.push(`<line x1="${M.left}" x2="${M.left + pw}" y1="${y(v).toFixed(1)}" y2="${y(v).toFixed(1)}" stroke="#eee"/>`);
    out.push(`<text x="${M.left - 6}" y="${(y(v) + 4).toFixed(1)}" text-anchor="end">${fmt(v)}</text>`);
  }
  for (let c = 0; c <= maxCalls; c += xStep) {
    out.push(`<text x="${x(c).toFixed(1)}" y="${y0 + M.top + ph + 16}" text-anchor="middle">${c}</text>`);
  }
  for (const [i, s] of series.entries()) {
    const pts = s.line.map((q) => `${x(q.calls).toFixed(1)},${y(q.v).toFixed(1)}`).join(" ");
    // The first run wide, the next dashed on top: equal curves (the wasm memory) both show.
    const stroke = i === 0 ? 'stroke-width="3" stroke-opacity="0.6"' : 'stroke-width="1.5" stroke-dasharray="6 3"';
    out.push(`<polyline points="${pts}" fill="none" stroke="${s.colour}" ${stroke}/>`);
    for (const q of s.dots) out.push(`<circle cx="${x(q.calls).toFixed(1)}" cy="${y(q.v).toFixed(1)}" r="3.5" fill="${s.colour}"/>`);
  }
  return out.join("\n");
}

const height = PANELS.length * H + 40;
const legend = RUNS.map((r, i) => `<rect x="${M.left + i * 130}" y="${height - 24}" width="14" height="4" fill="${r.colour}"/><text x="${M.left + 20 + i * 130}" y="${height - 18}">${r.name}</text>`);
const svg = [
  `<svg xmlns="http://www.w3.org/2000/svg" width="${W}" height="${height}" viewBox="0 0 ${W} ${height}" font-family="sans-serif" font-size="12">`,
  `<rect width="${W}" height="${height}" fill="white"/>`,
  ...PANELS.map((spec, i) => panel(spec, i * H)),
  ...legend,
  `<text x="${W - M.right}" y="${height - 18}" text-anchor="end">calls (reconstructions and edits)</text>`,
  "</svg>",
].join("\n");
writeFileSync(path.join(dir, "soak.svg"), svg + "\n");
console.log(`wrote ${path.join(dir, "soak.svg")}`);
