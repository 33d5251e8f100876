// Frames per second of `smirk.track` in Node on the CPU wasm build (single-threaded): the open
// default model on 30 frames of test_image1.png moved a few pixels from frame to frame (no
// landmarks: each crop is where the previous frame's face was), with the re-render (the
// translator and its cycle confidence, the default) and without it (`rerender: false`).
// Run: node pkg/bench/track-fps.mjs [frames]   (photos from ../shared or $SMIRK_SHARED)

import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";
import { Smirk } from "../index.js";
import { decodeImage } from "../wasm/smirk.js";
import { shifted } from "./frames.mjs";

const shared = process.env.SMIRK_SHARED ?? fileURLToPath(new URL("../../../shared/", import.meta.url));
const N = Number(process.argv[2] ?? 30);

const smirk = await Smirk.load(undefined, { backend: "cpu" });
const d = decodeImage(new Uint8Array(readFileSync(`${shared}/assets/smirk/samples/test_image1.png`)));
const photo = { data: d.takeData(), width: d.width, height: d.height };
d.free();

const frames = Array.from({ length: N }, (_, i) => shifted(photo, Math.round(4 * Math.sin(i / 4)), Math.round(2 * Math.cos(i / 5))));

console.log(`smirk.track, ${N} frames of ${photo.width}x${photo.height}, ${smirk.adapterName}, node ${process.version}`);
console.log(`warm-up ${(await smirk.warmUp()).toFixed(0)} ms`);
for (const rerender of [false, true, false, true]) {
  const stages = {};
  let found = 0;
  const t0 = performance.now();
  for await (const f of smirk.track(frames, { rerender })) {
    found += f.found;
    for (const [k, ms] of Object.entries(f.timings)) (stages[k] ??= []).push(ms);
  }
  const s = (performance.now() - t0) / 1000;
  const median = (v) => v.sort((a, b) => a - b)[v.length >> 1];
  const per = Object.entries(stages).map(([k, v]) => `${k} ${median(v).toFixed(1)}`).join(", ");
  console.log(`${rerender ? "with the re-render   " : "without the re-render"}: ${(N / s).toFixed(1)} fps (${((1000 * s) / N).toFixed(1)} ms a frame, ${found}/${N} found); median ms per stage: ${per}`);
}
