// Images in and out of the package: browser images and file bytes to RGBA pixels (decoding
// in the wasm core), RGBA results as ImageData, crop points back into the photo, and every
// failure as an `Error`.

import { decodeImage } from "./wasm/smirk.js";

/** Anything thrown (a wasm `JsError` is already an `Error`) as an `Error`. */
export function asError(e, context) {
  if (e instanceof Error) return e;
  return new Error(context ? `${context}: ${String(e)}` : String(e));
}

/** Run `f`, rethrowing whatever it throws as an `Error`. */
export function guard(f) {
  try {
    return f();
  } catch (e) {
    throw asError(e);
  }
}

/** Bytes of an ArrayBuffer, typed array or DataView, as a Uint8Array (no copy). */
export function bytesOf(x, what) {
  if (x instanceof Uint8Array) return x;
  if (x instanceof ArrayBuffer) return new Uint8Array(x);
  if (ArrayBuffer.isView(x)) return new Uint8Array(x.buffer, x.byteOffset, x.byteLength);
  throw new Error(`${what}: expected an ArrayBuffer or Uint8Array, got ${describe(x)}`);
}

export function describe(x) {
  if (x === null) return "null";
  if (typeof x !== "object") return typeof x;
  return x.constructor?.name ?? "object";
}

/** An RGBA picture as ImageData where the environment has it, else `{data, width, height}`. */
export function picture(rgba, width, height) {
  const data = new Uint8ClampedArray(rgba.buffer, rgba.byteOffset, rgba.length);
  if (typeof globalThis.ImageData === "function") return new globalThis.ImageData(data, width, height);
  return { data, width, height };
}

/** Crop pixels (N x 2 flattened) to photo pixels through the inverse of a photo → crop
 * similarity (3x3 row-major). */
export function cropToPhoto(points, m) {
  const det = m[0] * m[4] - m[1] * m[3];
  const out = new Float32Array(points.length);
  for (let i = 0; i + 1 < points.length; i += 2) {
    const x = points[i] - m[2];
    const y = points[i + 1] - m[5];
    out[i] = (m[4] * x - m[1] * y) / det;
    out[i + 1] = (-m[3] * x + m[0] * y) / det;
  }
  return out;
}

/**
 * MediaPipe's landmarks in any of their usual forms, as a flat Float32Array of photo pixels for
 * the core (which checks the count): flat pixel numbers (478 x 2 or x 3); nested
 * `[[x, y(, z)], …]` in pixels; `{x, y, z}` objects normalised to the image (what
 * `@mediapipe/tasks-vision` and `@mediapipe/face_mesh` return); or a FaceLandmarker result
 * (`{ faceLandmarks }`, its first face).
 */
export function landmarksOf(lm, width, height) {
  if (lm == null) return undefined;
  if (!Array.isArray(lm) && !ArrayBuffer.isView(lm) && Array.isArray(lm.faceLandmarks)) {
    if (lm.faceLandmarks.length === 0) throw new Error("landmarks: the FaceLandmarker result has no face (faceLandmarks is empty)");
    return landmarksOf(lm.faceLandmarks[0], width, height);
  }
  if (ArrayBuffer.isView(lm)) return Float32Array.from(lm);
  if (!Array.isArray(lm)) throw new Error(`landmarks: expected an array, a typed array or a FaceLandmarker result, got ${describe(lm)}`);
  const first = lm[0];
  if (typeof first === "number" || lm.length === 0) return Float32Array.from(lm);
  const out = new Float32Array(lm.length * 2);
  const normalised = first != null && typeof first === "object" && !Array.isArray(first);
  for (let i = 0; i < lm.length; i++) {
    const p = lm[i];
    const [x, y] = normalised ? [p?.x, p?.y] : Array.isArray(p) && (p.length === 2 || p.length === 3) ? p : [];
    if (!Number.isFinite(x) || !Number.isFinite(y)) {
      const form = normalised ? "{x, y, z} objects normalised to the image" : "[x, y] or [x, y, z] pixel pairs";
      throw new Error(`landmarks[${i}]: expected ${form} like landmarks[0], got ${JSON.stringify(p)}`);
    }
    if (normalised && (Math.abs(x) > 2 || Math.abs(y) > 2)) {
      throw new Error(`landmarks[${i}]: {x, y} objects are MediaPipe's normalised coordinates (0 to 1 across the image), got x=${x}, y=${y}; pass pixels as [[x, y], …] or a flat array`);
    }
    out[2 * i] = normalised ? x * width : x;
    out[2 * i + 1] = normalised ? y * height : y;
  }
  return out;
}

export async function pixelsOf(image) {
  if (image == null) throw new Error("image: none given");
  // Encoded file bytes (PNG, JPEG, WebP, BMP): decoded by the core.
  if (image instanceof ArrayBuffer || (ArrayBuffer.isView(image) && !("width" in image))) {
    return guard(() => {
      const d = decodeImage(bytesOf(image, "image"));
      try {
        return { data: d.takeData(), width: d.width, height: d.height };
      } finally {
        d.free(); // at once: the collector cannot see the wasm memory it holds (see coreOf)
      }
    });
  }
  if (typeof Blob !== "undefined" && image instanceof Blob) {
    return pixelsOf(new Uint8Array(await image.arrayBuffer()));
  }
  // ImageData and plain {data, width, height}.
  if ("data" in image && "width" in image && "height" in image) {
    return { data: bytesOf(image.data, "image.data"), width: image.width, height: image.height };
  }
  // Anything a 2D canvas can draw: ImageBitmap, <img>, <canvas>, OffscreenCanvas, <video>.
  const width = image.naturalWidth || image.videoWidth || image.width;
  const height = image.naturalHeight || image.videoHeight || image.height;
  if (!(width > 0 && height > 0)) {
    throw new Error(`image: ${describe(image)} has no size (not loaded yet?)`);
  }
  let canvas;
  if (typeof OffscreenCanvas === "function") {
    canvas = new OffscreenCanvas(width, height);
  } else if (typeof document !== "undefined") {
    canvas = document.createElement("canvas");
    canvas.width = width;
    canvas.height = height;
  } else {
    throw new Error(`image: cannot read a ${describe(image)} without a canvas; pass {data, width, height} or encoded bytes`);
  }
  const ctx = canvas.getContext("2d", { willReadFrequently: true });
  ctx.drawImage(image, 0, 0, width, height);
  const d = ctx.getImageData(0, 0, width, height);
  return { data: bytesOf(d.data, "image"), width, height };
}
