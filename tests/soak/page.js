// The soak in the browser: window.soak, driven by chromium.mjs over playwright (which takes the
// memory samples from outside, over CDP). The package's open default on the CPU backend; the
// photo as an ImageBitmap, the way a page passes a decoded picture (each reconstruction then
// reads it through a canvas).

import { Smirk } from "../../pkg/index.js";
import init from "../../pkg/wasm/smirk.js";
import { createSoak, freeWasmBytes, plan } from "./soak-core.js";

let smirk = null;
let soak = null;
let wasm = null;
const status = document.getElementById("status");

window.soak = {
  /** Load the model and the photo; resolves to what the driver reports. */
  async start(scale, leak, photoUrl) {
    const res = await fetch(photoUrl);
    if (!res.ok) throw new Error(`photo ${photoUrl}: HTTP ${res.status}`);
    const photo = await createImageBitmap(await res.blob());
    const t = performance.now();
    smirk = await Smirk.load(null, { backend: "cpu" });
    const loadMs = performance.now() - t;
    wasm = await init();
    soak = createSoak(smirk, photo, plan(scale, leak), wasm);
    status.textContent = "loaded";
    return { loadMs, backend: smirk.backend, photo: [photo.width, photo.height], userAgent: navigator.userAgent };
  },
  /** The next n calls; resolves to {calls}, the count so far. */
  async run(n) {
    const calls = await soak.run(n);
    status.textContent = `${calls} calls`;
    return { calls };
  },
  wasmBytes: () => wasm.memory.buffer.byteLength,
  /** The wasm heap's free space (soak-core.js); grows the memory: after the last sample. */
  freeWasmBytes: () => freeWasmBytes(wasm),
  stats: () => soak.stats(),
  free() {
    smirk.free();
    status.textContent = "freed";
  },
};
document.body.dataset.ready = "1";
