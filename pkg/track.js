// smirk.track: faces through a sequence of frames (a video), over the wasm core's TrackerCore
// (src/wasm/track.rs, on the library's track::Tracker): each frame reconstructed — from its
// landmarks when given, else cropped where the previous frame's face was — and its parameters
// smoothed over time by the one-euro filter. This file checks the options, turns frames into
// pixels and shapes each frame's result; the numbers and their errors are the core's.

import { TrackerCore } from "./wasm/smirk.js";
import { describe, guard, landmarksOf, pixelsOf } from "./images.js";

/** The core's options JSON from `track`'s options (smoothing on by default with the core's
 * knobs; `rerender` on by default: the translator, and so `confidence`, on each frame). */
export function trackerOptionsJson(options) {
  const { smooth = true, seed = 0, rerender = true } = options;
  if (typeof rerender !== "boolean") throw new Error(`track: rerender: expected true or false, got ${JSON.stringify(rerender)}`);
  let s;
  if (smooth === true) s = "default";
  else if (smooth === false || smooth === null) s = null;
  else if (typeof smooth === "object") {
    const known = ["minCutoff", "beta", "dCutoff"];
    const unknown = Object.keys(smooth).filter((k) => !known.includes(k));
    if (unknown.length) throw new Error(`track: smooth: unknown option ${JSON.stringify(unknown[0])} (expected minCutoff, beta, dCutoff)`);
    for (const k of known) {
      if (smooth[k] !== undefined && !(typeof smooth[k] === "number" && Number.isFinite(smooth[k]))) {
        throw new Error(`track: smooth.${k}: expected a finite number, got ${typeof smooth[k] === "number" ? smooth[k] : describe(smooth[k])}`);
      }
    }
    s = { ...smooth };
  } else {
    throw new Error(`track: smooth: expected true, false or { minCutoff, beta, dCutoff }, got ${JSON.stringify(smooth)}`);
  }
  if (!Number.isInteger(seed) || seed < 0 || seed > 0xffffffff) throw new Error(`track: seed: expected an integer in [0, 2^32), got ${seed}`);
  return JSON.stringify({ smooth: s, seed, rerender });
}

/** A frame as `{ image, time?, landmarks? }`: a bare image, or the object form. */
function frameOf(item) {
  if (item != null && typeof item === "object" && "image" in item && !("data" in item && "width" in item)) return item;
  return { image: item };
}

/**
 * A frame's result without what an edit needs and without the photo-sized pictures (a video's
 * frames add up, and reading them out of the core costs a tenth of a frame): the fields of
 * `reconstruct`'s result but `overlay`, `crop`, `masked` and `synth`.
 */
function lean(r, ctx) {
  return {
    params: ctx.params(r.params),
    vertices: r.vertices,
    faces: ctx.faces,
    landmarks: r.landmarks,
    landmarkIndices: ctx.landmarkIndices,
    cropTransform: r.cropTransform,
    render: ctx.picture(r.render),
    warnings: r.warnings,
    timings: JSON.parse(r.timings),
    fit: JSON.parse(r.fit),
    blendshapes: JSON.parse(r.blendshapes),
  };
}

function checkOptions(options) {
  const { fps = 30, signal, onProgress, editable = false } = options;
  if (!(typeof fps === "number" && Number.isFinite(fps) && fps > 0)) throw new Error(`track: fps: expected a number > 0, got ${JSON.stringify(fps)}`);
  if (signal != null && typeof signal.aborted !== "boolean") throw new Error("track: signal: expected an AbortSignal");
  if (onProgress != null && typeof onProgress !== "function") throw new Error("track: onProgress: expected a function");
  if (typeof editable !== "boolean") throw new Error(`track: editable: expected true or false, got ${JSON.stringify(editable)}`);
  return { fps, signal, onProgress, editable };
}

/**
 * The async generator behind `Smirk.track`. `ctx` is the model's side of it: `module` (its wasm
 * module; null for the CPU build's), `run(call)` (a call on the model's core, with its GPU
 * fallback), `reconstruction(r, photo)` (the package's reconstruction object of a
 * ReconstructionCore), `params(json)` (FlameParams of the core's JSON), `picture(rgba)` (a
 * crop-sized picture), `faces` and `landmarkIndices`. Options are checked and the tracker built at the call, so bad options
 * throw there, before any frame.
 */
export function track(ctx, frames, options = {}) {
  if (options == null || typeof options !== "object") throw new Error("track: options: expected an object");
  if (frames == null || (typeof frames[Symbol.asyncIterator] !== "function" && typeof frames[Symbol.iterator] !== "function")) {
    throw new Error(`track: frames: expected an iterable or async iterable of images or { image, time, landmarks }, got ${describe(frames)}`);
  }
  const { fps, signal, onProgress, editable } = checkOptions(options);
  const Tracker = ctx.module ? ctx.module.TrackerCore : TrackerCore;
  if (!Tracker) throw new Error("track: this package's WebGPU wasm has no tracker (an older build): rebuild it with scripts/build-pkg.sh");
  const tracker = guard(() => new Tracker(trackerOptionsJson(options)));
  return (async function* frames_() {
    try {
      let index = 0;
      let last = -Infinity;
      for await (const item of frames) {
        if (signal?.aborted) break;
        const { image, time, landmarks } = frameOf(item);
        const t = time ?? index / fps;
        if (!(typeof t === "number" && Number.isFinite(t))) throw new Error(`track: frame ${index}: time: expected seconds (a finite number), got ${JSON.stringify(time)}`);
        if (!(t > last)) throw new Error(`track: frame ${index}: time ${t} s is not after the previous frame's (${last} s)`);
        const px = await pixelsOf(image);
        const lm = landmarks == null ? undefined : landmarksOf(landmarks, px.width, px.height);
        const f = await ctx.run((core) => tracker.trackAsync(core, px.data, px.width, px.height, t, lm));
        const out = guard(() => {
          try {
            const r = f.takeReconstruction();
            let rec;
            try {
              rec = editable ? ctx.reconstruction(r, px) : lean(r, ctx);
            } finally {
              r.free();
            }
            const confidence = f.confidence;
            return Object.assign(rec, {
              frame: f.frame,
              time: f.timeS,
              found: f.found,
              rawParams: ctx.params(f.rawParams),
              ...(confidence != null ? { confidence } : {}),
            });
          } finally {
            f.free();
          }
        });
        last = t;
        index++;
        onProgress?.({ frame: out.frame, time: out.time });
        yield out;
        if (signal?.aborted) break;
      }
    } finally {
      try {
        tracker.free();
      } catch {
        // freed already
      }
    }
  })();
}
