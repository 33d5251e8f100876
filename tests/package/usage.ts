// Every public function and option of smirk-wasm, typed as an app writes them: type-checked by
// `tsc --strict` against the installed package's index.d.ts, then run against the installed
// package in Node (scripts/test-package.sh), so the declarations and the runtime cannot drift
// apart unnoticed. Usage: node out/usage.js PHOTO.png

import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import Default, {
  DEFAULT_BUNDLE,
  Smirk,
  type Changes,
  type EditResult,
  type FitReport,
  type FlameParams,
  type ImageInput,
  type LoadOptions,
  type ModelInfo,
  type NormalizedLandmark,
  type OneEuroOptions,
  type Picture,
  type Reconstruction,
  type ReconstructOptions,
  type TrackedFrame,
  type TrackFrame,
} from "smirk-wasm";

const photoPath = process.argv[2];
if (!photoPath) throw new Error("usage: node out/usage.js PHOTO.png");
const photo: Uint8Array = new Uint8Array(readFileSync(photoPath));

async function rejects(p: Promise<unknown>, needle: string): Promise<void> {
  await assert.rejects(p, (e: unknown) => e instanceof Error && e.message.includes(needle));
}

const stages = new Set<string>();
const options: LoadOptions = {
  backend: "auto",
  onProgress: (fraction: number, stage: "wasm" | "download" | "decode") => {
    assert.ok(fraction >= 0 && fraction <= 1);
    stages.add(stage);
  },
  onFallback: (reason: string) => console.log("fallback:", reason),
};
assert.equal(Default, Smirk);
assert.ok(DEFAULT_BUNDLE instanceof URL);

// Loading: the default, then from bytes and from a path.
const smirk: Smirk = await Smirk.load(undefined, options);
assert.deepEqual([...stages].sort(), ["decode", "download", "wasm"]);
const model: ModelInfo = smirk.model;
assert.equal(model.isDefault, true);
assert.equal(model.nonCommercial, true);
console.log(`model: ${model.name}; ${model.licence}; face model ${model.faceModel.name.slice(0, 40)}…`);
const backend: "webgpu" | "cpu" = smirk.backend;
assert.equal(backend, "cpu"); // Node has no WebGPU
assert.equal(typeof smirk.adapterName, "string");
assert.match(smirk.fallbackReason ?? "", /WebGPU/);
assert.equal(smirk.imageSize, smirk.manifest.image_size);
assert.equal(smirk.manifest.format, "smirk-bundle");
const fromBytes = await Smirk.load(new Uint8Array(readFileSync(DEFAULT_BUNDLE)), { backend: "cpu" });
const fromPath = await Smirk.load(DEFAULT_BUNDLE.pathname);
assert.equal(fromBytes.model.isDefault, false);
assert.equal(fromPath.model.name, model.name);
fromPath.free();
await rejects(Smirk.load(new Uint8Array(16)), "bundle");
await rejects(Smirk.load(undefined, { backend: "webgpu" }), "webgpu");

// Settings.
smirk.mirrorAverage = true;
smirk.views = 3;
smirk.fit = 5;
assert.deepEqual([smirk.mirrorAverage, smirk.views, smirk.fit], [true, 3, 5]);
assert.throws(() => (smirk.views = 4));
smirk.mirrorAverage = false;
smirk.views = 1;

// Reconstruction from each image form, with each kind of face hint.
const warm: number = await smirk.warmUp();
assert.ok(warm > 0);
const rec: Reconstruction = await smirk.reconstruct(photo, { seed: 1 });
const decoded: Picture = rec.overlay;
const asPixels: ImageInput = { data: decoded.data, width: decoded.width, height: decoded.height };
const again = await smirk.reconstruct(asPixels, { box: [20, 20, 200, 200] });
await smirk.reconstruct(photo.buffer.slice(photo.byteOffset, photo.byteOffset + photo.byteLength) as ArrayBuffer);
await smirk.reconstruct(new Blob([photo as Uint8Array<ArrayBuffer>]));
const pairs: number[][] = Array.from({ length: 478 }, (_, i) => {
  const a = (2 * Math.PI * i) / 478;
  return [128 + 60 * Math.cos(a), 130 + 80 * Math.sin(a)];
});
const normalised: NormalizedLandmark[] = pairs.map(([x, y]) => ({ x: x / decoded.width, y: y / decoded.height, z: 0 }));
const hints: ReconstructOptions[] = [
  { landmarks: new Float32Array(pairs.flat()) },
  { landmarks: pairs.flat() },
  { landmarks: pairs },
  { landmarks: normalised },
  { landmarks: { faceLandmarks: [normalised] } },
];
for (const hint of hints) {
  const r = await smirk.reconstruct(photo, hint);
  const fit: FitReport | null = r.fit;
  assert.ok(fit && fit.steps > 0 && fit.errorAfterPx >= 0 && typeof fit.kept === "boolean");
}
const params: FlameParams = rec.params;
for (const k of ["shape", "expression", "pose", "jaw", "eyelid", "cam"] as const) assert.ok(params[k] instanceof Float32Array, k);
assert.equal(rec.vertices.length % 3, 0);
assert.equal(rec.faces.length % 3, 0);
assert.equal(rec.landmarks.length, rec.landmarkIndices.length * 2);
assert.equal(rec.cropTransform.length, 9);
for (const p of [rec.crop, rec.render, rec.overlay, rec.masked, rec.synth]) assert.ok(p && p.width > 0 && p.data.length === p.width * p.height * 4);
assert.ok(Array.isArray(rec.warnings) && rec.timings.total > 0);
assert.notDeepEqual(again.cropTransform, rec.cropTransform);

// Edits, the render of parameters alone, export, events, bad input.
const changes: Changes = { jaw: 0.3, "expression.3": 1.5, eyelid: [1, 0] };
const edit: EditResult = await smirk.edit(rec, changes, { seed: 2, photo: true });
assert.ok(edit.photo && edit.photo.width === decoded.width);
assert.equal(edit.params.jaw[0], Math.fround(0.3));
assert.equal(edit.vertices.length, rec.vertices.length);
assert.equal(edit.landmarks.length, rec.landmarks.length);
for (const p of [edit.render, edit.masked, edit.synth]) assert.equal(p.width, smirk.imageSize);
const noPhoto = await smirk.edit(rec, {}, { photo: false });
assert.equal(noPhoto.photo, undefined);
assert.ok(noPhoto.timings.total > 0);
const render: Picture = await smirk.render(rec.params);
assert.equal(render.width, smirk.imageSize);
const obj: string = smirk.exportObj(rec);
assert.match(obj, /^v /m);
const glb: Uint8Array = smirk.exportGlb(rec, { targets: 5, globalPose: false });
assert.equal(new TextDecoder().decode(glb.subarray(0, 4)), "glTF");

// A video: frames in, smoothed reads out; confidence and blendshapes where the bundle has them.
assert.ok(rec.confidence === null || (rec.confidence > 0 && rec.confidence <= 1));
assert.ok(rec.blendshapes === null || typeof rec.blendshapes.jawOpen === "number");
const knobs: OneEuroOptions = { minCutoff: 1.5, beta: 0.5 };
const frames: TrackFrame[] = [asPixels, { image: asPixels, time: 0.1 }];
const tracked: TrackedFrame[] = [];
for await (const f of smirk.track(frames, { smooth: knobs, rerender: false, onProgress: ({ frame }) => assert.ok(frame >= 0) })) tracked.push(f);
assert.deepEqual(tracked.map((f) => f.frame), [0, 1]);
assert.ok(tracked[1].found && tracked[1].rawParams.expression instanceof Float32Array);
assert.match(smirk.exportObj(tracked[1]), /^v /m);
smirk.addEventListener("fallback", () => {});
assert.equal(await Smirk.loseWebGpuDeviceForTesting(), false);
await rejects(smirk.edit(rec, { nose: 1 }), "nose");
await rejects(smirk.reconstruct(new Uint8Array([1, 2, 3])), "not an image");

// Converting FLAME + SMIRK files: the asset names, and a clear error for files that are not.
const names: string[] = await Smirk.assetFileNames();
assert.ok(names.includes("l_eyelid.npy"));
const empty = new Uint8Array(0);
await rejects(
  Smirk.convert({
    flame: empty,
    assets: {
      "l_eyelid.npy": empty,
      "r_eyelid.npy": empty,
      "landmark_embedding.npy": empty,
      "mediapipe_landmark_embedding.npz": empty,
      "FLAME_masks.pkl": empty,
      "FLAME_masks_triangles.npy": empty,
    },
    f16: true,
  }),
  "",
);

fromBytes.free();
smirk.free();
await rejects(smirk.reconstruct(photo), "freed");
console.log(`usage: every public function ran as typed (reconstruct ${rec.timings.total.toFixed(0)} ms, edit ${edit.timings.total.toFixed(0)} ms)`);
