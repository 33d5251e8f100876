// smirk: SMIRK 3D face reconstruction in WebAssembly. (API contract; keep in sync with src/wasm.rs
// and pkg/index.js.)

export type Backend = "auto" | "webgpu" | "cpu";

export interface LoadOptions {
  /** "auto" (default): WebGPU when the browser has it, else CPU. */
  backend?: Backend;
  /** Download/decoding progress in [0, 1], with a stage name. */
  onProgress?: (fraction: number, stage: string) => void;
}

/** Pixels in any form the browser has; in Node, `{ data, width, height }` (RGBA or RGB bytes). */
export type ImageInput =
  | ImageData
  | ImageBitmap
  | HTMLImageElement
  | HTMLCanvasElement
  | OffscreenCanvas
  | { data: Uint8Array | Uint8ClampedArray; width: number; height: number };

export interface ReconstructOptions {
  /** MediaPipe's 478 landmarks in photo pixels, 478x2 or 478x3 flattened. */
  landmarks?: Float32Array;
  /** Face box [x, y, width, height] in photo pixels, used when there are no landmarks. */
  box?: [number, number, number, number];
  /** Seed of the masking step's random mesh points (default 0). */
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
  /** Per-stage timings in milliseconds. */
  timings: Record<string, number>;
}

/** Parameter changes: whole arrays or single values ("expression.3": 1.5, jaw: 0.3). */
export type Changes = Partial<Record<keyof FlameParams, Float32Array | number[] | number>> & Record<string, number | number[] | Float32Array>;

export interface EditResult {
  render: Picture;
  masked: Picture;
  synth: Picture;
  params: FlameParams;
  timings: Record<string, number>;
}

export interface BundleManifest {
  format: string;
  version: number;
  storage: "f32" | "f16";
  model: { name: string; licence: string; source: string };
  assets: { name: string; licence: string; source: string };
  weights: { name: string; licence: string; source: string } | null;
  parameter_counts: Record<string, number>;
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

export declare class Smirk {
  static load(bundle: ArrayBuffer | Uint8Array | string | URL, options?: LoadOptions): Promise<Smirk>;
  /** Build a bundle from a user's own FLAME + SMIRK files, entirely in the page. */
  static convert(input: ConvertInput): Promise<Uint8Array>;
  readonly backend: "webgpu" | "cpu";
  readonly adapterName: string;
  readonly manifest: BundleManifest;
  reconstruct(image: ImageInput, options?: ReconstructOptions): Promise<Reconstruction>;
  edit(reconstruction: Reconstruction, changes: Changes, options?: { seed?: number }): Promise<EditResult>;
  /** The shaded mesh only, for parameters in the crop of `reconstruction`. */
  render(params: FlameParams): Promise<Picture>;
  exportObj(reconstruction: Reconstruction): string;
  free(): void;
}
