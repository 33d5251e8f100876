// smirk: SMIRK 3D face reconstruction in WebAssembly. (The API of pkg/index.js, over the wasm
// core of src/wasm/; keep the three in sync.)

export type Backend = "auto" | "webgpu" | "cpu";

export interface LoadOptions {
  /**
   * "auto" (default): WebGPU where `navigator.gpu` gives an adapter (and the package has its
   * WebGPU wasm), else the CPU — `fallbackReason` says why. "webgpu": WebGPU or an Error saying
   * why not. "cpu": burn's flex backend in WebAssembly, and the WebGPU wasm is never fetched.
   */
  backend?: Backend;
  /** Called with the reason when a WebGPU model falls back to the CPU mid-run. */
  onFallback?: (reason: string) => void;
  /** Progress in [0, 1] of each stage: "wasm" (start), "download" (URL bundles), "decode". */
  onProgress?: (fraction: number, stage: "wasm" | "download" | "decode") => void;
}

/**
 * Pixels in any form the browser has; `{ data, width, height }` (RGBA or RGB bytes, told
 * apart by length) anywhere; or the bytes of an encoded PNG / JPEG / WebP / BMP file
 * (`Uint8Array`, `ArrayBuffer`, `Blob`), decoded by the package — the easy way in Node.
 */
export type ImageInput =
  | ImageData
  | ImageBitmap
  | HTMLImageElement
  | HTMLVideoElement
  | HTMLCanvasElement
  | OffscreenCanvas
  | { data: Uint8Array | Uint8ClampedArray; width: number; height: number }
  | Uint8Array
  | ArrayBuffer
  | Blob;

/** A landmark as `@mediapipe/tasks-vision` returns it: x, y in [0, 1] across the image. */
export interface NormalizedLandmark {
  x: number;
  y: number;
  z?: number;
}

export interface ReconstructOptions {
  /**
   * MediaPipe's 478 landmarks: photo pixels as 478x2 or 478x3 flattened or as `[[x, y(, z)], …]`;
   * or the `{x, y, z}` objects normalised to the image that MediaPipe's JS APIs return
   * (`result.faceLandmarks[0]`), or the FaceLandmarker result itself (its first face).
   */
  landmarks?: Float32Array | ArrayLike<number> | number[][] | NormalizedLandmark[] | { faceLandmarks: NormalizedLandmark[][] };
  /** Face box [x, y, width, height] in photo pixels, used when there are no landmarks. */
  box?: [number, number, number, number];
  /** Seed of the masking step's random mesh points, an integer in [0, 2^32) (default 0). */
  seed?: number;
}

export interface FlameParams {
  shape: Float32Array;
  expression: Float32Array;
  /** Global rotation, axis-angle (3). */
  pose: Float32Array;
  /** [opening, side, side]. */
  jaw: Float32Array;
  /** [left, right] closure in [0, 1]. */
  eyelid: Float32Array;
  /** Orthographic camera [s, tx, ty]. */
  cam: Float32Array;
}

/** A plain RGBA picture (ImageData where the environment has it). */
export interface Picture {
  data: Uint8ClampedArray;
  width: number;
  height: number;
}

/**
 * What `reconstruct` returns. `edit` needs this very object (the library keeps what an edit
 * needs beside it, in JavaScript typed arrays freed with it); a copy (`{...rec}`,
 * structuredClone) can be read but not edited.
 */
export interface Reconstruction {
  params: FlameParams;
  /** Model-space vertices, V x 3 flattened (metres). */
  vertices: Float32Array;
  /** Triangles, F x 3 flattened. */
  faces: Uint32Array;
  /** The 105 MediaPipe landmarks projected into the photo, 105 x 2 flattened (pixels). */
  landmarks: Float32Array;
  /** Which of MediaPipe's 478 points those 105 are. */
  landmarkIndices: Uint32Array;
  /** Photo → crop similarity, 3x3 row-major. */
  cropTransform: Float64Array;
  /** The 224 crop the encoder saw. */
  crop: Picture;
  /** The shaded 224 render of the face region. */
  render: Picture;
  /** The render pasted on the photo. */
  overlay: Picture;
  /** The translator's masked input and its output, when the bundle has a translator. */
  masked?: Picture;
  synth?: Picture;
  /** Warnings (e.g. a skipped self-crop). */
  warnings: string[];
  /**
   * Milliseconds per stage: crop, encoder, "flame+render", mask, translator (the last two with
   * a translator), and total.
   */
  timings: Record<string, number>;
  /** The test-time fit (`smirk.fit` steps on the given landmarks), or null when none ran. A
   * fit that ended with a larger landmark error is dropped (`kept: false`, the network's
   * parameters stand, and a warning says so). */
  fit: FitReport | null;
  /**
   * ARKit's 52 blendshape scores (`{ jawOpen: 0.4, ... }`, each in [0, 1], MediaPipe's names
   * and order, then `tongueOut`) from the bundle's fitted map, or null when the bundle has
   * none (see docs/blendshapes.md for which names it reads).
   */
  blendshapes: Record<string, number> | null;
  /**
   * How well the parameters explain the photo, in (0, 1], higher is better: SMIRK's cycle —
   * the unedited re-render read by the encoder again, and how far its face lands from this
   * one's (docs/usage.md, "Confidence"). Null when the bundle has no translator.
   */
  confidence: number | null;
}

export interface FitReport {
  /** Linearisations made (at most `smirk.fit`). */
  steps: number;
  /** Mean distance of the fitted landmarks to MediaPipe's, in crop pixels, before and after. */
  errorBeforePx: number;
  errorAfterPx: number;
  kept: boolean;
}

/**
 * Parameter changes, applied to `reconstruction.params`: `name: number` sets every element
 * (except `jaw`, the opening jaw[0]), `"name.index": number` one element, `name: array` the
 * whole field (same length). Unknown names, out-of-range indices and non-finite values are
 * Errors, and then nothing is changed.
 */
export type Changes = Partial<Record<keyof FlameParams, Float32Array | number[] | number>> & Record<string, number | number[] | Float32Array>;

export interface EditResult {
  /** The whole photo with the new expression: the re-render pasted back at the photo's size
   * where the edit changed the face, under a feathered mask, colours matched; every other
   * pixel is the photo's own. Absent with `{ photo: false }`. */
  photo?: Picture;
  /** The edited mesh: model-space vertices (V x 3 flattened) and its landmarks in the photo
   * (as `Reconstruction.landmarks`), for an overlay and a 3D view that follow the edit. */
  vertices: Float32Array;
  landmarks: Float32Array;
  render: Picture;
  masked: Picture;
  synth: Picture;
  params: FlameParams;
  /** ARKit's blendshape scores of the edited parameters, or null (see `Reconstruction`). */
  blendshapes: Record<string, number> | null;
  timings: Record<string, number>;
}

/** One video frame for `track`: an image, or the image with its time and landmarks. */
export type TrackFrame =
  | ImageInput
  | {
      image: ImageInput;
      /** Seconds since the video's start, increasing; default `index / fps`. */
      time?: number;
      /** MediaPipe's 478 landmarks for this frame, in any form `reconstruct` takes; without
       * them the frame is cropped where the previous frame's face was. */
      landmarks?: ReconstructOptions["landmarks"];
    };

/** The one-euro filter's knobs (Casiez et al. 2012): `minCutoff` (Hz) smooths a still face,
 * `beta` lets fast moves through with less lag, `dCutoff` (Hz) smooths the speed estimate.
 * Each one left out is the default's (1.5, 0.5, 1). */
export interface OneEuroOptions {
  minCutoff?: number;
  beta?: number;
  dCutoff?: number;
}

export interface TrackOptions {
  /** Smoothing over time: true (default: the one-euro filter with its default knobs), false
   * (each frame's own read), or the knobs. Bad knobs (beta < 0, a cutoff ≤ 0) are an Error. */
  smooth?: boolean | OneEuroOptions;
  /** Frame rate for frames without a `time` (default 30). */
  fps?: number;
  /** Stops cleanly after the current frame (the generator then returns). */
  signal?: AbortSignal;
  /** Called as each frame is tracked, before it is yielded. */
  onProgress?: (progress: { frame: number; time: number }) => void;
  /** Run the translator on each frame (default true): its masked photo and re-render, and
   * `confidence`. False makes a frame cheaper. */
  rerender?: boolean;
  /** Keep what `edit` needs with each frame, and its `overlay`, `crop`, `masked` and `synth`
   * pictures (default false: a video's frames add up; `render` is always kept). */
  editable?: boolean;
  /** Seed of the masking step's random mesh points (as `reconstruct`'s). */
  seed?: number;
}

/** One tracked frame: a `Reconstruction` of the smoothed parameters (`params`, `vertices`,
 * `landmarks` are smoothed; the crop is the frame's own), which `exportObj` takes, and `edit`
 * with `editable: true`; the photo-sized pictures only with `editable`. */
export interface TrackedFrame extends Omit<Reconstruction, "overlay" | "crop" | "confidence" | "blendshapes"> {
  /** Index since the start, frames where the face was lost included. */
  frame: number;
  /** Seconds. */
  time: number;
  /** False when the face was lost: the previous frame's result is held (and a warning says so). */
  found: boolean;
  /** The frame's own read, before smoothing. */
  rawParams: FlameParams;
  /** The cycle confidence in (0, 1], higher is better, when the re-render ran; a frame below
   * the library's threshold also has a "low confidence" warning. */
  confidence?: number;
  /** ARKit's blendshape scores (`{ name: score }`), or null when the bundle has no map. */
  blendshapes: Record<string, number> | null;
  overlay?: Picture;
  crop?: Picture;
}

/** The loaded model as a visitor should see it (from the manifest). */
export interface ModelInfo {
  /** The networks' name (the face model's when the bundle has no networks). */
  name: string;
  /** Their licence: the open default's is non-commercial research use only. */
  licence: string;
  /** Where they came from (a training recipe and run, or a release). */
  source: string;
  /** True when any part's licence (face model, assets, weights) says non-commercial. */
  nonCommercial: boolean;
  faceModel: { name: string; licence: string };
  /** How the bundle was made (may be empty). */
  notes: string;
  /** Loaded by `Smirk.load()` without a bundle: the open default shipped in the package. */
  isDefault: boolean;
}

export interface BundleManifest {
  format: string;
  version: number;
  storage: "f32" | "f16";
  model: { name: string; licence: string; source: string };
  assets: { name: string; licence: string; source: string };
  weights: { name: string; licence: string; source: string } | null;
  parameter_counts: Record<string, number>;
  image_size?: number;
  notes?: string;
  [key: string]: unknown;
}

export interface ConvertInput {
  /** FLAME 2020 generic_model.pkl (or .npz). */
  flame: Uint8Array | ArrayBuffer;
  /** SMIRK's assets by file name. */
  assets: {
    "l_eyelid.npy": Uint8Array | ArrayBuffer;
    "r_eyelid.npy": Uint8Array | ArrayBuffer;
    "landmark_embedding.npy": Uint8Array | ArrayBuffer;
    "mediapipe_landmark_embedding.npz": Uint8Array | ArrayBuffer;
    "FLAME_masks.pkl": Uint8Array | ArrayBuffer;
    "FLAME_masks_triangles.npy": Uint8Array | ArrayBuffer;
  };
  /** SMIRK_em1.pt. */
  checkpoint?: Uint8Array | ArrayBuffer;
  f16?: boolean;
}

/**
 * Every method rejects (or throws) an `Error` with the library's message on bad input; the
 * instance keeps working afterwards. On WebGPU, a call that fails on the GPU (a lost device, a
 * failed readback) moves the model to the CPU — `backend` becomes "cpu", `fallbackReason` says
 * why, a "fallback" event (with `reason`) is dispatched and `onFallback` called — and the call
 * is run again there, so it still resolves.
 */
export declare class Smirk extends EventTarget {
  /** A bundle's bytes, or its URL (fetched with progress; in Node a path or file: URL is read). */
  /** `bundle` omitted (or null): the open default shipped in the package ({@link DEFAULT_BUNDLE}). */
  static load(bundle?: ArrayBuffer | Uint8Array | string | URL | null, options?: LoadOptions): Promise<Smirk>;
  /** Build a bundle from a user's own FLAME + SMIRK files, entirely in the page. */
  static convert(input: ConvertInput): Promise<Uint8Array>;
  /** The asset file names `convert` takes (the keys of `ConvertInput.assets`). */
  static assetFileNames(): Promise<string[]>;
  /** Where the model runs now. */
  readonly backend: "webgpu" | "cpu";
  /** The WebGPU adapter (as the browser describes it), or "cpu (burn flex)". */
  readonly adapterName: string;
  /** Why the model is not on WebGPU although "auto"/"webgpu" asked for it; null otherwise. */
  readonly fallbackReason: string | null;
  /** Side of the square crop, renders and re-renders: 224 for SMIRK, the bundle's `image_size`. */
  readonly imageSize: number;
  /** Mirror averaging (off by default): reconstructions also encode the crop mirrored left to
   * right and average the two reads — one more encoder call, a lower landmark error. */
  mirrorAverage: boolean;
  /** Test-time views (1 by default; 1, 3, 5, 7 or 9): reconstructions read the face in this
   * many crops — the crop itself, zoomed by ±7% and/or moved by 2% of its side — and average
   * the reads: one encoder call per view (two with mirror averaging), a lower landmark error. */
  views: number;
  /** Test-time landmark fitting (0, off, by default; the demo uses 5): reconstructions given
   * MediaPipe's landmarks take this many Levenberg-Marquardt steps on them after the encoder. */
  fit: number;
  readonly manifest: BundleManifest;
  /** Name, licence and provenance of the loaded model. The default one is for non-commercial
   * research use only; load another with `Smirk.load(urlOrBytes)` (see the package README). */
  readonly model: ModelInfo;
  reconstruct(image: ImageInput, options?: ReconstructOptions): Promise<Reconstruction>;
  /** `options.photo` (true by default) also composes the edit into the whole photo
   * (`result.photo`); the reconstruction keeps a reference to the photo's pixels for that. */
  edit(reconstruction: Reconstruction | TrackedFrame, changes: Changes, options?: { seed?: number; photo?: boolean }): Promise<EditResult>;
  /** Runs the model once on a blank picture (a reconstruction, and an edit where the bundle has
   * a translator), results dropped, so that the first real call does not pay for compiling the
   * wasm code (or the WebGPU shaders); resolves to the milliseconds it took. */
  warmUp(): Promise<number>;
  /** The shaded 224 render of the mesh only, for parameters (in their crop's camera). */
  render(params: FlameParams): Promise<Picture>;
  /** Wavefront OBJ of the reconstruction's mesh. */
  exportObj(reconstruction: Reconstruction | TrackedFrame): string;
  /** glTF 2.0 binary (.glb): the neutral shaped mesh, the expression blendshapes (all, or the
   * `targets` strongest) and the two eyelids as morph targets with the reconstruction's values
   * as default weights, FLAME's joints as a skin with the jaw (and with `globalPose`, true by
   * default, the head) rotation. FLAME's pose correctives are not in the file. */
  exportGlb(reconstruction: Reconstruction | TrackedFrame, options?: { targets?: number; globalPose?: boolean }): Uint8Array;
  /** glTF 2.0 binary of a tracked video: the frames with a face, their parameters at their
   * times, as one animation of the morph weights and joint rotations (LINEAR). */
  exportGlbAnimation(frames: TrackedFrame[], options?: { targets?: number; globalPose?: boolean }): Uint8Array;
  /** Faces through a video: one result per frame, in order, each frame reconstructed (from
   * its landmarks, or cropped where the last face was) and its parameters smoothed over time.
   * Bad options throw at the call; a failing frame (another size than the first, a time that
   * does not move forward) rejects that `next()`, the frames before it staying valid. */
  track(frames: Iterable<TrackFrame> | AsyncIterable<TrackFrame>, options?: TrackOptions): AsyncGenerator<TrackedFrame, void, undefined>;
  /** For tests: destroy the page's WebGPU device, as a GPU reset would. False if WebGPU never started. */
  static loseWebGpuDeviceForTesting(): Promise<boolean>;
  /** Release the model's memory; later calls reject with an Error. */
  free(): void;
}

export default Smirk;

/** URL of the open default bundle inside the package (`models/smirk-open.bundle`). */
export declare const DEFAULT_BUNDLE: URL;
