// smirk: SMIRK 3D face reconstruction in WebAssembly — the public API (see index.d.ts).
//
// This file is the JavaScript half of the package, over the wasm core's low-level classes
// (src/wasm/): it turns browser images into pixels, downloads a bundle with progress,
// starts the wasm (in browsers from a URL beside this file, in Node from the file system),
// shapes results as index.d.ts says (typed arrays, ImageData) and makes every failure an
// `Error`. All numerical work, validation of values and error messages are the core's.
//
// Two wasm builds: wasm/ (the CPU backend, small; always loaded: convert and image decoding
// live there too) and wasm-webgpu/ (burn-wgpu and the GPU rasterizer as well, larger), loaded
// only for backend "auto" / "webgpu" in a browser with WebGPU. A WebGPU model that fails on
// the GPU (a lost device, a failed readback) is rebuilt on the CPU from the bundle bytes it
// keeps for that, in the same wasm module so its reconstructions stay editable.

import init, { SmirkCore, assetFileNames, convert as coreConvert } from "./wasm/smirk.js";
import { asError, bytesOf, cropToPhoto, guard, landmarksOf, picture, pixelsOf } from "./images.js";
import { track as trackFrames } from "./track.js";

const CPU = "cpu";
const WEBGPU = "webgpu";

/** True in Node (no DOM; the wasm file is read from disk, not fetched). */
const isNode =
  typeof process !== "undefined" && process.versions != null && process.versions.node != null &&
  typeof window === "undefined";

let wasmReady = null;

/** Instantiate the wasm once (a failed start is retried on the next call). */
function startWasm() {
  if (!wasmReady) {
    wasmReady = (async () => {
      const url = new URL("./wasm/smirk_bg.wasm", import.meta.url);
      if (isNode) {
        const { readFile } = await import("node:fs/promises");
        await init({ module_or_path: await readFile(url) });
      } else {
        await init({ module_or_path: url });
      }
    })().catch((e) => {
      wasmReady = null;
      throw asError(e, "starting the wasm module");
    });
  }
  return wasmReady;
}

let gpuReady = null;

/** The browser's default WebGPU adapter, or an Error saying why there is none. */
async function webGpuAdapter() {
  if (typeof navigator === "undefined" || !navigator.gpu) {
    throw new Error("this environment has no WebGPU (navigator.gpu is missing)");
  }
  const adapter = await navigator.gpu.requestAdapter();
  if (!adapter) throw new Error("navigator.gpu.requestAdapter() found no adapter");
  return adapter;
}

/** A software adapter (e.g. chromium's SwiftShader): slower than the CPU backend. */
function isFallbackAdapter(adapter) {
  return !!(adapter.info?.isFallbackAdapter ?? adapter.isFallbackAdapter);
}

/** The WebGPU wasm build, started, and burn-wgpu up on the browser's adapter (once). */
function startWebGpu() {
  if (!gpuReady) {
    gpuReady = (async () => {
      const adapter = await webGpuAdapter();
      let m;
      try {
        m = await import("./wasm-webgpu/smirk.js");
      } catch (e) {
        throw new Error(`this package was built without its WebGPU wasm (wasm-webgpu/): ${e?.message ?? e}`);
      }
      await m.default({ module_or_path: new URL("./wasm-webgpu/smirk_bg.wasm", import.meta.url) });
      // The browser describes its adapter better than wgpu's AdapterInfo does on the web.
      const info = adapter.info ?? {};
      const described = [info.vendor, info.architecture, info.device, info.description].filter(Boolean).join(" ");
      const wgpuName = await m.initWebGpu();
      const adapterName = described ? `${described} (WebGPU${adapter.isFallbackAdapter || info.isFallbackAdapter ? ", fallback adapter" : ""})` : wgpuName;
      // A lost device can leave GPU calls pending forever: its `lost` promise is what tells.
      const gpu = { module: m, adapterName, lostReason: null };
      const device = m.webGpuDevice();
      gpu.lost = device?.lost
        ? device.lost.then((info) => (gpu.lostReason = `the WebGPU device was lost (${info?.reason ?? "unknown"}${info?.message ? `: ${info.message}` : ""})`))
        : new Promise(() => {});
      return gpu;
    })().catch((e) => {
      gpuReady = null;
      throw asError(e, "starting WebGPU");
    });
  }
  return gpuReady;
}

const PARAM_FIELDS = ["shape", "expression", "pose", "jaw", "eyelid", "cam"];

/** The core's parameter JSON as FlameParams (Float32Arrays). */
function paramsFromJson(json) {
  const p = JSON.parse(json);
  return Object.fromEntries(PARAM_FIELDS.map((k) => [k, Float32Array.from(p[k])]));
}

/** JSON for the core: typed arrays as plain arrays (NaN becomes null, which the core refuses). */
function toJson(obj) {
  return JSON.stringify(obj, (_, v) => (ArrayBuffer.isView(v) ? Array.from(v) : v));
}

function seedOf(options) {
  const seed = options?.seed ?? 0;
  if (!Number.isInteger(seed) || seed < 0 || seed > 0xffffffff) {
    throw new Error(`seed: expected an integer in [0, 2^32), got ${seed}`);
  }
  return seed;
}

/** The open default bundle inside the package: an open face model (MediaPipe geometry, no
 * FLAME) and weights trained by smirk-trainer (see the package README for its licence). */
export const DEFAULT_BUNDLE = new URL("./models/smirk-open.bundle", import.meta.url);

/** A bundle's URL: in browsers relative to the page; in Node a URL, or a file path. */
async function urlOf(bundle) {
  if (bundle instanceof URL) return bundle;
  if (!isNode) return new URL(bundle, globalThis.location?.href);
  if (/^(https?|file|data):/i.test(bundle)) return new URL(bundle);
  const { pathToFileURL } = await import("node:url");
  const { resolve } = await import("node:path");
  return pathToFileURL(resolve(bundle));
}

/** Download a bundle, reporting progress when the server gives its length. */
async function download(url, onProgress) {
  if (isNode && url.protocol === "file:") {
    const { readFile } = await import("node:fs/promises");
    const bytes = new Uint8Array(await readFile(url));
    onProgress?.(1, "download");
    return bytes;
  }
  const res = await fetch(url);
  if (!res.ok) throw new Error(`bundle ${url}: HTTP ${res.status} ${res.statusText}`);
  const total = Number(res.headers.get("content-length")) || 0;
  if (!res.body || !total) {
    const bytes = new Uint8Array(await res.arrayBuffer());
    onProgress?.(1, "download");
    return bytes;
  }
  const out = new Uint8Array(total);
  let got = 0;
  const reader = res.body.getReader();
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    if (got + value.length > total) throw new Error(`bundle ${url}: longer than its Content-Length`);
    out.set(value, got);
    got += value.length;
    onProgress?.(got / total, "download");
  }
  return got === total ? out : out.subarray(0, got);
}

/**
 * Per reconstruction, what an edit needs (the crop, the hull's points, the screen vertices:
 * typed arrays, kept out of the plain result object). Held here, not in the wasm memory: the
 * garbage collector sees a typed array's size but not the wasm memory a small wrapper holds, so
 * the core's objects are freed as soon as they are read (holding them grew the memory ~6 MB a
 * photo in Node, unbounded until a collection a small JS heap seldom runs).
 */
const coreOf = new WeakMap();

/** What a visitor needs to know about the loaded model, from its manifest: the networks' name,
 * licence and provenance (the face model's where the bundle has no networks). */
function modelInfo(manifest, isDefault) {
  const w = manifest.weights ?? manifest.model;
  const licences = [manifest.model, manifest.assets, manifest.weights].filter(Boolean).map((p) => p.licence);
  return {
    name: w.name,
    licence: w.licence,
    source: w.source ?? "",
    nonCommercial: licences.some((l) => /non-commercial/i.test(l ?? "")),
    faceModel: { name: manifest.model.name, licence: manifest.model.licence },
    notes: manifest.notes ?? "",
    isDefault,
  };
}

const made = Symbol("Smirk.load");

export class Smirk extends EventTarget {
  #core;
  #module;
  #gpu;
  #bytes;
  #backend;
  #adapterName;
  #fallbackReason;
  #onFallback;
  #faces;
  #landmarkIndices;

  /** Use `Smirk.load`. */
  constructor(token, core, { module, gpu = null, backend, bytes = null, fallbackReason = null, onFallback, isDefault = false } = {}) {
    if (token !== made) throw new Error("use Smirk.load(bundle) to make a Smirk");
    super();
    this.#core = core;
    this.#module = module;
    this.#gpu = gpu;
    this.#backend = backend;
    this.#bytes = bytes;
    this.#adapterName = gpu?.adapterName ?? core.adapterName;
    this.#fallbackReason = fallbackReason;
    this.#onFallback = onFallback;
    this.manifest = JSON.parse(core.manifest);
    this.model = modelInfo(this.manifest, isDefault);
    /** Side of the square crop, renders and re-renders (224 for SMIRK; the bundle says). */
    this.imageSize = this.manifest.image_size ?? 224;
    this.#faces = core.faces;
    this.#landmarkIndices = core.landmarkIndices;
  }

  /** "webgpu" or "cpu": where this model runs now. */
  get backend() {
    return this.#backend;
  }

  /** The adapter's name on WebGPU, "cpu (burn flex)" on the CPU. */
  get adapterName() {
    return this.#adapterName;
  }

  /** Why this model is not on WebGPU although "auto" or "webgpu" asked for it (null otherwise). */
  get fallbackReason() {
    return this.#fallbackReason;
  }

  /** Mirror averaging: reconstructions also encode the crop mirrored left to right and
   * average the two reads (one more encoder call; lower landmark error). Off by default. */
  get mirrorAverage() {
    return this.#live().mirrorAverage;
  }

  set mirrorAverage(on) {
    if (typeof on !== "boolean") throw new Error(`mirrorAverage: expected true or false, got ${JSON.stringify(on)}`);
    guard(() => this.#live().setMirrorAverage(on));
  }

  /** Test-time views: reconstructions read the face in this many crops (1, 3, 5, 7 or 9: the
   * crop itself, zoomed by ±7% and/or moved by 2% of its side) and average the reads — one
   * encoder call per view (two with mirror averaging). 1 by default. */
  get views() {
    return this.#live().views;
  }

  set views(n) {
    if (!Number.isInteger(n) || n < 1) throw new Error(`views: expected 1, 3, 5, 7 or 9, got ${JSON.stringify(n)}`);
    guard(() => this.#live().setViews(n));
  }

  /** Test-time landmark fitting: reconstructions given MediaPipe's landmarks take this many
   * Levenberg-Marquardt steps on them after the encoder (a few milliseconds; a much lower
   * landmark error on unfamiliar photos). 0 (off) by default; the demo uses 5. */
  get fit() {
    return this.#live().fit;
  }

  set fit(steps) {
    if (!Number.isInteger(steps) || steps < 0) throw new Error(`fit: expected a whole number of steps (0 turns it off), got ${JSON.stringify(steps)}`);
    guard(() => this.#live().setFit(steps));
  }

  static async load(bundle, options = {}) {
    const { backend = "auto", onProgress, onFallback } = options;
    if (backend !== "auto" && backend !== CPU && backend !== WEBGPU) {
      throw new Error(`backend ${JSON.stringify(backend)}: expected "auto", "webgpu" or "cpu"`);
    }
    onProgress?.(0, "wasm");
    await startWasm();
    let gpu = null;
    let why = null;
    if (backend !== CPU) {
      try {
        // "auto" leaves a software adapter alone: measured in chromium, SwiftShader runs the
        // networks far slower than the CPU backend (docs/usage.md); "webgpu" takes it anyway.
        if (backend === "auto" && isFallbackAdapter(await webGpuAdapter())) {
          throw new Error('the only WebGPU adapter is a software fallback (slower than the CPU backend); ask for backend "webgpu" to use it anyway');
        }
        gpu = await startWebGpu();
        if (gpu.lostReason) throw new Error(`${gpu.lostReason} earlier in this page; reload the page to use WebGPU again`);
      } catch (e) {
        if (backend === WEBGPU) throw new Error(`backend "webgpu": ${e.message}`);
        why = e.message;
      }
    }
    let bytes;
    // No bundle: the project's open default, shipped in the package (models/).
    const isDefault = bundle === undefined || bundle === null;
    if (isDefault) bundle = DEFAULT_BUNDLE;
    if (typeof bundle === "string" || bundle instanceof URL) {
      bytes = await download(await urlOf(bundle), onProgress);
    } else {
      bytes = bytesOf(bundle, "bundle");
    }
    onProgress?.(0, "decode");
    let smirk = null;
    if (gpu) {
      try {
        const core = gpu.module.SmirkCore.newWebGpu(bytes);
        smirk = new Smirk(made, core, { module: gpu.module, gpu, backend: WEBGPU, bytes, onFallback, isDefault });
      } catch (e) {
        if (backend === WEBGPU) throw asError(e);
        why = `building the model on WebGPU failed: ${asError(e).message}`;
      }
    }
    if (!smirk) {
      const core = guard(() => new SmirkCore(bytes));
      smirk = new Smirk(made, core, { module: null, backend: CPU, fallbackReason: why, onFallback, isDefault });
    }
    onProgress?.(1, "decode");
    return smirk;
  }

  static async convert(input) {
    if (input == null || typeof input !== "object") throw new Error("convert: expected {flame, assets, checkpoint?, f16?}");
    await startWasm();
    const assets = input.assets ?? {};
    const names = Object.keys(assets);
    const files = names.map((n) => bytesOf(assets[n], `assets[${JSON.stringify(n)}]`));
    const flame = bytesOf(input.flame, "flame");
    const checkpoint = input.checkpoint == null ? undefined : bytesOf(input.checkpoint, "checkpoint");
    return guard(() => coreConvert(flame, names, files, checkpoint, !!input.f16));
  }

  /** The asset file names `convert` takes. */
  static async assetFileNames() {
    await startWasm();
    return assetFileNames();
  }

  #live() {
    if (!this.#core) throw new Error("this Smirk instance was freed");
    return this.#core;
  }

  /**
   * `call(core)` on this model's core; when it fails on the GPU, the model moves to the CPU
   * (same wasm module, so reconstructions stay editable), says so, and `call` runs again there.
   */
  async #run(call) {
    if (this.#backend === WEBGPU && this.#gpu.lostReason) this.#fallBack(this.#gpu.lostReason);
    const core = this.#live();
    if (this.#backend !== WEBGPU) {
      try {
        return await call(core);
      } catch (e) {
        throw asError(e);
      }
    }
    const lost = Symbol("lost");
    try {
      const out = await Promise.race([call(core), this.#gpu.lost.then(() => lost)]);
      if (out !== lost) return out;
      // The device went away while the call was pending (it may never settle): drop it.
      this.#fallBack(this.#gpu.lostReason);
      return await call(this.#live());
    } catch (e) {
      if (this.#backend !== WEBGPU) throw asError(e);
      let failure = e instanceof WebAssembly.RuntimeError ? `the wasm trapped: ${e.message}` : null;
      try {
        failure ??= core.gpuFailure ?? null;
      } catch (e2) {
        failure ??= `the WebGPU core is unusable: ${asError(e2).message}`;
      }
      if (failure == null) throw asError(e); // bad input: an Error on any backend
      this.#fallBack(failure);
      return await call(this.#live());
    }
  }

  #fallBack(failure) {
    const old = this.#core;
    const mirror = this.#core.mirrorAverage;
    const views = this.#core.views;
    const fit = this.#core.fit;
    this.#core = guard(() => new this.#module.SmirkCore(this.#bytes));
    if (mirror) guard(() => this.#core.setMirrorAverage(true));
    if (views !== 1) guard(() => this.#core.setViews(views));
    if (fit !== 0) guard(() => this.#core.setFit(fit));
    this.#bytes = null;
    try {
      old.free();
    } catch {
      // a core that trapped mid-call may refuse; it is dropped either way
    }
    this.#backend = CPU;
    this.#adapterName = this.#core.adapterName;
    this.#fallbackReason = `WebGPU failed mid-run (${failure}); this model now runs on the CPU`;
    this.#onFallback?.(this.#fallbackReason);
    const event = new Event("fallback");
    event.reason = this.#fallbackReason;
    this.dispatchEvent(event);
  }

  async reconstruct(image, options = {}) {
    this.#live();
    const px = await pixelsOf(image);
    const seed = seedOf(options);
    const landmarks = landmarksOf(options.landmarks, px.width, px.height);
    const box = options.box == null ? undefined : Float32Array.from(options.box);
    const r = await this.#run((core) => core.reconstructAsync(px.data, px.width, px.height, landmarks, box, seed));
    return guard(() => {
      try {
        return this.#reconstruction(r, px);
      } finally {
        r.free();
      }
    });
  }

  /** The JavaScript reconstruction from the core's `r`: its results, and what an edit needs (coreOf). */
  #reconstruction(r, photo) {
    const masked = r.masked;
    const synth = r.synth;
    const rec = {
      params: paramsFromJson(r.params),
      vertices: r.vertices,
      faces: this.#faces,
      landmarks: r.landmarks,
      landmarkIndices: this.#landmarkIndices,
      cropTransform: r.cropTransform,
      crop: picture(r.crop, this.imageSize, this.imageSize),
      render: picture(r.render, this.imageSize, this.imageSize),
      overlay: picture(r.takeOverlay(), r.width, r.height),
      ...(masked ? { masked: picture(masked, this.imageSize, this.imageSize) } : {}),
      ...(synth ? { synth: picture(synth, this.imageSize, this.imageSize) } : {}),
      warnings: r.warnings,
      timings: JSON.parse(r.timings),
      fit: JSON.parse(r.fit),
      blendshapes: JSON.parse(r.blendshapes),
      confidence: r.confidence ?? null,
    };
    coreOf.set(rec, { crop: r.cropImage, hull: r.hullPoints, screen: r.screenVertices, module: this.#module, photo });
    return rec;
  }

  async edit(reconstruction, changes = {}, options = {}) {
    this.#live();
    const state = reconstruction == null ? undefined : coreOf.get(reconstruction);
    if (!state) {
      throw new Error("edit: not a reconstruction returned by reconstruct() (a copy loses its state); reconstruct again");
    }
    if (state.module !== this.#module) {
      throw new Error("edit: this reconstruction was made by a model on another backend's wasm; reconstruct it with this model");
    }
    const seed = seedOf(options);
    const params = toJson(reconstruction.params);
    const json = toJson(changes);
    const { photo: wantPhoto = true } = options;
    if (typeof wantPhoto !== "boolean") throw new Error(`edit: photo: expected true or false, got ${JSON.stringify(wantPhoto)}`);
    const p = wantPhoto && state.photo ? state.photo : null;
    const e = await this.#run((core) =>
      core.editAsync(state.crop, state.hull, state.screen, params, json, seed, p?.data, p?.width ?? 0, p?.height ?? 0, p ? reconstruction.cropTransform : undefined),
    );
    return guard(() => {
      try {
        const edited = p ? e.takePhoto() : undefined;
        return {
          ...(edited ? { photo: picture(edited, p.width, p.height) } : {}),
          vertices: e.vertices,
          landmarks: cropToPhoto(e.landmarksCrop, reconstruction.cropTransform),
          render: picture(e.render, this.imageSize, this.imageSize),
          masked: picture(e.masked, this.imageSize, this.imageSize),
          synth: picture(e.synth, this.imageSize, this.imageSize),
          params: paramsFromJson(e.params),
          blendshapes: JSON.parse(e.blendshapes),
          timings: JSON.parse(e.timings),
        };
      } finally {
        e.free();
      }
    });
  }

  async render(params) {
    this.#live();
    const json = toJson(params);
    const rgba = await this.#run((core) => core.renderAsync(json));
    return picture(rgba, this.imageSize, this.imageSize);
  }

  /**
   * Runs the model once on a blank picture — a reconstruction, and an edit where the bundle has
   * a translator — and drops the results, so that the first real call does not pay for
   * compiling the wasm code it runs (or, on WebGPU, the shaders). Measured in Node on the open
   * default: the first `reconstruct` of a photo 241-262 ms cold, 94-95 ms after a warm-up,
   * 65-68 ms steady. Changes nothing else (settings, results). Resolves to the milliseconds it
   * took.
   */
  async warmUp() {
    this.#live();
    const s = this.imageSize;
    const blank = { data: new Uint8ClampedArray(s * s * 4).fill(128), width: s, height: s };
    const t = performance.now();
    const rec = await this.reconstruct(blank, { box: [s / 5, s / 5, (4 * s) / 5, (4 * s) / 5] });
    if (rec.synth) await this.edit(rec, {});
    return performance.now() - t;
  }

  exportObj(reconstruction) {
    const core = this.#live();
    if (!reconstruction?.vertices) throw new Error("exportObj: expected a reconstruction with vertices");
    return guard(() => core.exportObj(Float32Array.from(reconstruction.vertices)));
  }

  /** glTF 2.0 binary (.glb) of the reconstruction's face: morph targets and a skin (see
   * docs/usage.md, "glTF export"). `targets`: keep the N strongest expression blendshapes. */
  exportGlb(reconstruction, { targets, globalPose = true } = {}) {
    const core = this.#live();
    if (!reconstruction?.params) throw new Error("exportGlb: expected a reconstruction with params");
    if (targets != null && !(Number.isInteger(targets) && targets >= 0)) throw new Error("exportGlb: targets must be a whole number >= 0");
    return guard(() => core.exportGlb(toJson(reconstruction.params), targets ?? undefined, Boolean(globalPose)));
  }

  /** glTF 2.0 binary (.glb) of a tracked video: the frames where the face was found (`found`
   * not false), their `params` at their `time`, as one animation (options as `exportGlb`'s). */
  exportGlbAnimation(frames, { targets, globalPose = true } = {}) {
    const core = this.#live();
    if (!Array.isArray(frames)) throw new Error("exportGlbAnimation: expected an array of tracked frames");
    if (targets != null && !(Number.isInteger(targets) && targets >= 0)) throw new Error("exportGlbAnimation: targets must be a whole number >= 0");
    const keyframes = frames.filter((f) => f?.found !== false).map((f, i) => {
      if (!f?.params || !Number.isFinite(f.time)) throw new Error(`exportGlbAnimation: frame ${i} needs params and a time`);
      return `{"time":${f.time},"params":${toJson(f.params)}}`;
    });
    if (!keyframes.length) throw new Error("exportGlbAnimation: no frame with a face");
    return guard(() => core.exportGlbAnimation(`[${keyframes.join(",")}]`, targets ?? undefined, Boolean(globalPose)));
  }

  /** Faces through a video's frames, smoothed over time: an async generator of one result per
   * frame (pkg/track.js; index.d.ts, `TrackOptions`). */
  track(frames, options = {}) {
    this.#live();
    return trackFrames({
      module: this.#module,
      run: (call) => this.#run(call),
      reconstruction: (r, photo) => this.#reconstruction(r, photo),
      params: paramsFromJson,
      picture: (rgba) => picture(rgba, this.imageSize, this.imageSize),
      faces: this.#faces,
      landmarkIndices: this.#landmarkIndices,
    }, frames, options);
  }

  /**
   * For tests: destroy the page's WebGPU device (as a GPU reset would); the next call on a
   * WebGPU model then falls back to the CPU. False when WebGPU was never started.
   */
  static async loseWebGpuDeviceForTesting() {
    if (!gpuReady) return false;
    const { module } = await gpuReady;
    return module.loseWebGpuDeviceForTesting();
  }

  free() {
    if (this.#core) {
      this.#core.free();
      this.#core = null;
      this.#bytes = null;
    }
  }
}

export default Smirk;
