// The npm package in Node: a bundle converted from the fixtures by Smirk.convert (the
// browser's path: every file as bytes), reconstruct / edit / render / exportObj on
// test_image2.png, and bad input as `Error`s with the core's message, the instance working
// after each. Fixtures from ../shared (or $SMIRK_SHARED); run with `node --test pkg/test/`.

import { test, before } from "node:test";
import assert from "node:assert/strict";
import { execFileSync } from "node:child_process";
import { mkdtempSync, readFileSync, rmSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { fileURLToPath } from "node:url";
import { Smirk } from "../index.js";

const shared = process.env.SMIRK_SHARED ?? fileURLToPath(new URL("../../../shared/", import.meta.url));
const file = (p) => readFileSync(`${shared}/${p}`);
const photoBytes = () => new Uint8Array(file("assets/smirk/samples/test_image2.png"));

let bundle, smirk, rec;

before(async () => {
  const names = await Smirk.assetFileNames();
  const t0 = performance.now();
  bundle = await Smirk.convert({
    flame: file("reference/flame_synthetic_py2.pkl"),
    assets: Object.fromEntries(names.map((n) => [n, file(`assets/smirk/${n}`)])),
    checkpoint: file("reference/smirk_random.pt"),
    f16: true,
  });
  const t1 = performance.now();
  const stages = [];
  smirk = await Smirk.load(bundle, { onProgress: (f, stage) => stages.push([stage, f]) });
  const t2 = performance.now();
  rec = await smirk.reconstruct(photoBytes());
  const t3 = performance.now();
  console.log(
    `convert ${(t1 - t0).toFixed(0)} ms (${(bundle.length / 1e6).toFixed(1)} MB), ` +
      `load ${(t2 - t1).toFixed(0)} ms, reconstruct ${(t3 - t2).toFixed(0)} ms`,
    rec.timings,
  );
  assert.deepEqual(stages.at(-1), ["decode", 1]);
});

test("load reports the backend, adapter and manifest", () => {
  assert.equal(smirk.backend, "cpu");
  assert.equal(smirk.adapterName, "cpu (burn flex)");
  // Loaded with the default "auto": why it is not on WebGPU.
  assert.match(smirk.fallbackReason, /no WebGPU/);
  assert.ok(smirk instanceof EventTarget);
  assert.equal(smirk.manifest.format, "smirk-bundle");
  assert.equal(smirk.manifest.storage, "f16");
  assert.ok(smirk.manifest.parameter_counts.encoder > 3_000_000);
  // Converted from FLAME: its licence says non-commercial; not the package's default.
  assert.equal(smirk.model.name, smirk.manifest.weights.name);
  assert.equal(smirk.model.nonCommercial, true);
  assert.equal(smirk.model.isDefault, false);
});

test("reconstruct gives typed arrays and pictures of the documented shapes", () => {
  const p = rec.params;
  assert.deepEqual(
    Object.fromEntries(Object.entries(p).map(([k, v]) => [k, [v.constructor.name, v.length]])),
    {
      shape: ["Float32Array", 300],
      expression: ["Float32Array", 50],
      pose: ["Float32Array", 3],
      jaw: ["Float32Array", 3],
      eyelid: ["Float32Array", 2],
      cam: ["Float32Array", 3],
    },
  );
  assert.ok(rec.vertices instanceof Float32Array && rec.vertices.length === 5023 * 3);
  assert.ok(rec.faces instanceof Uint32Array && rec.faces.length % 3 === 0 && rec.faces.length > 0);
  assert.ok(rec.landmarks instanceof Float32Array && rec.landmarks.length === 105 * 2);
  assert.ok(rec.landmarkIndices instanceof Uint32Array && rec.landmarkIndices.length === 105);
  assert.ok(rec.cropTransform instanceof Float64Array && rec.cropTransform.length === 9);
  for (const k of ["crop", "render", "masked", "synth"]) {
    assert.equal(rec[k].width, 224, k);
    assert.ok(rec[k].data instanceof Uint8ClampedArray && rec[k].data.length === 224 * 224 * 4, k);
  }
  assert.deepEqual([rec.overlay.width, rec.overlay.height, rec.overlay.data.length], [256, 256, 256 * 256 * 4]);
  assert.ok(rec.timings.encoder > 0 && rec.timings.total >= rec.timings.encoder);
  assert.ok(Array.isArray(rec.warnings));
});

test("pixels and encoded bytes of the same photo give the same reconstruction", async () => {
  const { decodeImage } = await import("../wasm/smirk.js");
  const d = decodeImage(photoBytes());
  const again = await smirk.reconstruct({ data: d.takeData(), width: d.width, height: d.height });
  assert.deepEqual(again.params, rec.params);
  assert.deepEqual(again.synth.data, rec.synth.data);
});

test("landmarks and a box are used", async () => {
  // 478 points on an ellipse around the photo's centre (the fixture model's random weights
  // find no face of their own to use).
  const l = new Float32Array(478 * 2);
  for (let i = 0; i < 478; i++) {
    const a = (2 * Math.PI * i) / 478;
    l[2 * i] = 128 + 60 * Math.cos(a);
    l[2 * i + 1] = 130 + 80 * Math.sin(a);
  }
  const withLandmarks = await smirk.reconstruct(photoBytes(), { landmarks: l });
  assert.deepEqual(withLandmarks.warnings, []);
  const withBox = await smirk.reconstruct(photoBytes(), { box: [20, 20, 200, 200] });
  assert.notDeepEqual(withBox.cropTransform, rec.cropTransform);

  // MediaPipe's other forms give the same crop: nested pixel pairs (with or without z), the JS
  // API's {x, y, z} objects normalised to the photo (256 x 256), and a FaceLandmarker result.
  const pairs = Array.from({ length: 478 }, (_, i) => [l[2 * i], l[2 * i + 1]]);
  const objects = pairs.map(([x, y]) => ({ x: x / 256, y: y / 256, z: 0.01 }));
  for (const landmarks of [pairs, pairs.map((p) => [...p, 3]), objects, { faceLandmarks: [objects] }]) {
    const r = await smirk.reconstruct(photoBytes(), { landmarks });
    for (let k = 0; k < 9; k++) assert.ok(Math.abs(r.cropTransform[k] - withLandmarks.cropTransform[k]) < 1e-4, `crop ${k}`);
  }
  await failsWith(() => smirk.reconstruct(photoBytes(), { landmarks: objects.map((p) => ({ x: p.x * 256, y: p.y * 256 })) }), "landmarks[0]: {x, y} objects are MediaPipe's normalised");
  await failsWith(() => smirk.reconstruct(photoBytes(), { landmarks: [...pairs.slice(0, 9), [1], ...pairs.slice(10)] }), "landmarks[9]: expected [x, y] or [x, y, z] pixel pairs");
  await failsWith(() => smirk.reconstruct(photoBytes(), { landmarks: { faceLandmarks: [] } }), "has no face");
  await failsWith(() => smirk.reconstruct(photoBytes(), { landmarks: pairs.slice(1) }), "landmarks");
});

test("edit applies the changes and re-renders", async () => {
  const e = await smirk.edit(rec, { jaw: 0.3, "expression.3": 1.5, eyelid: new Float32Array([1, 0]) });
  assert.ok(Math.abs(e.params.jaw[0] - 0.3) < 1e-7);
  assert.equal(e.params.jaw[1], rec.params.jaw[1]);
  assert.equal(e.params.expression[3], 1.5);
  assert.deepEqual(Array.from(e.params.eyelid), [1, 0]);
  assert.deepEqual(e.params.shape, rec.params.shape);
  for (const k of ["render", "masked", "synth"]) assert.equal(e[k].data.length, 224 * 224 * 4, k);
  assert.notDeepEqual(e.render.data, rec.render.data);
  assert.ok(e.timings.translator > 0);
  // The whole photo with the edit: the photo's size, its corner untouched, the face changed.
  assert.deepEqual([e.photo.width, e.photo.height], [rec.overlay.width, rec.overlay.height]);
  const original = rec.overlay.data; // the overlay keeps the photo outside the render
  assert.deepEqual(Array.from(e.photo.data.slice(0, 4)), Array.from(original.slice(0, 4)));
  assert.notDeepEqual(e.photo.data, original);
  const noPhoto = await smirk.edit(rec, { jaw: 0.3 }, { photo: false });
  assert.equal(noPhoto.photo, undefined);
  await assert.rejects(() => smirk.edit(rec, { jaw: 0.3 }, { photo: "yes" }), /photo: expected true or false/);
  // The edited mesh and its landmarks in the photo; with no changes, the reconstruction's.
  assert.equal(e.vertices.length, rec.vertices.length);
  assert.notDeepEqual(e.vertices, rec.vertices);
  // No changes: the reconstruction's own render, mesh and landmarks, and the photo as it was.
  const same = await smirk.edit(rec, {});
  assert.deepEqual(same.render.data, rec.render.data);
  assert.deepEqual(same.vertices, rec.vertices);
  for (let i = 0; i < rec.landmarks.length; i++) assert.ok(Math.abs(same.landmarks[i] - rec.landmarks[i]) < 1e-3, `landmark ${i}`);
  // (an unchanged face changes no pixel: the photo back, bit for bit)
  const { decodeImage } = await import("../wasm/smirk.js");
  const d = decodeImage(photoBytes());
  const pixels = d.takeData();
  d.free();
  assert.deepEqual(Array.from(same.photo.data), Array.from(pixels));
});

test("render draws the shaded mesh of parameters", async () => {
  const pic = await smirk.render(rec.params);
  assert.deepEqual(pic.data, rec.render.data);
});

test("exportObj writes every vertex and triangle", () => {
  const obj = smirk.exportObj(rec);
  const lines = obj.split("\n");
  assert.equal(lines.filter((s) => s.startsWith("v ")).length, 5023);
  assert.equal(lines.filter((s) => s.startsWith("f ")).length, rec.faces.length / 3);
});

/** `f` rejects with an Error whose message contains `needle`, and the instance still works. */
async function failsWith(f, needle) {
  await assert.rejects(f, (e) => {
    assert.ok(e instanceof Error, `not an Error: ${e}`);
    assert.ok(e.message.includes(needle), `"${e.message}" lacks "${needle}"`);
    return true;
  });
  const pic = await smirk.render(rec.params);
  assert.equal(pic.data.length, 224 * 224 * 4);
}

test("bad input is an Error with the core's message, and the instance still works", async () => {
  await failsWith(() => Smirk.load(bundle.subarray(0, bundle.length >> 1)), "truncated or corrupt");
  await failsWith(() => Smirk.load(new Uint8Array(10)), "bundle");
  await failsWith(() => smirk.reconstruct({ data: new Uint8Array(99), width: 10, height: 10 }), "10x10x3 or x4 bytes, got 99 bytes");
  const nan = new Float32Array(478 * 2).fill(100);
  nan[7] = NaN;
  await failsWith(() => smirk.reconstruct(photoBytes(), { landmarks: nan }), "landmark 3 is [100.0, NaN]");
  await failsWith(() => smirk.reconstruct(photoBytes(), { landmarks: new Float32Array(10) }), "landmarks");
  await failsWith(() => smirk.reconstruct(new Uint8Array([1, 2, 3])), "not an image");
  await failsWith(() => smirk.edit(rec, { nose: 1 }), 'unknown parameter "nose"');
  await failsWith(() => smirk.edit(rec, { jaw: NaN }), "not a number");
  await failsWith(() => smirk.edit(rec, { eyelid: [1, 2, 3] }), "eyelid");
  await failsWith(() => smirk.edit({ ...rec }, { jaw: 0.1 }), "not a reconstruction returned by reconstruct()");
  await failsWith(() => smirk.render({ ...rec.params, cam: new Float32Array(2) }), "cam");
  // Node has no navigator.gpu: "webgpu" is refused with the reason, "auto" is the CPU.
  await failsWith(() => Smirk.load(bundle, { backend: "webgpu" }), 'backend "webgpu": this environment has no WebGPU');
  await failsWith(() => Smirk.convert({ flame: new Uint8Array(4), assets: {} }), "missing l_eyelid.npy");
  // After all that, a full edit still works.
  const e = await smirk.edit(rec, { jaw: 0.2 });
  assert.ok(Math.abs(e.params.jaw[0] - 0.2) < 1e-7);
});

test("a bundle loads from a file path and a file: URL in Node", async () => {
  const { writeFileSync, rmSync } = await import("node:fs");
  const { tmpdir } = await import("node:os");
  const { join } = await import("node:path");
  const { pathToFileURL } = await import("node:url");
  const path = join(tmpdir(), `smirk-test-${process.pid}.bundle`);
  writeFileSync(path, bundle);
  try {
    for (const source of [path, pathToFileURL(path), pathToFileURL(path).href]) {
      const stages = [];
      const s = await Smirk.load(source, { onProgress: (f, stage) => stages.push(stage) });
      assert.deepEqual(s.manifest, smirk.manifest);
      assert.ok(stages.includes("download"));
      s.free();
    }
    await assert.rejects(() => Smirk.load(path + ".missing"), (e) => e instanceof Error && /ENOENT/.test(e.message));
  } finally {
    rmSync(path, { force: true });
  }
});

test("warmUp runs the model once and leaves the instance's results and settings as they were", async () => {
  const other = await Smirk.load(bundle);
  try {
    other.views = 3;
    const ms = await other.warmUp();
    assert.ok(Number.isFinite(ms) && ms > 0, `warm-up took ${ms} ms`);
    assert.equal(other.views, 3);
    other.views = 1;
    // The same reconstruction and edit as an instance that never warmed up.
    const r = await other.reconstruct(photoBytes());
    assert.deepEqual(r.params, rec.params);
    assert.deepEqual(r.synth.data, rec.synth.data);
    const e = await other.edit(r, { jaw: 0.3 });
    assert.deepEqual(e.synth.data, (await smirk.edit(rec, { jaw: 0.3 })).synth.data);
  } finally {
    other.free();
  }
  await assert.rejects(() => other.warmUp(), /freed/);
});

test("nothing of a reconstruction or an edit stays in the wasm memory", () => {
  // In a process of its own: this one's wasm memory has room to spare from the conversion.
  const dir = mkdtempSync(join(tmpdir(), "smirk-memory-"));
  try {
    writeFileSync(join(dir, "model.bundle"), bundle);
    writeFileSync(join(dir, "photo.png"), photoBytes());
    const script = `
      import { readFileSync } from "node:fs";
      import { Smirk } from ${JSON.stringify(new URL("../index.js", import.meta.url).href)};
      import init from ${JSON.stringify(new URL("../wasm/smirk.js", import.meta.url).href)};
      const smirk = await Smirk.load(readFileSync(process.argv[1]));
      const memory = (await init()).memory;
      const photo = new Uint8Array(readFileSync(process.argv[2]));
      const round = async () => smirk.edit(await smirk.reconstruct(photo), { jaw: 0.2 });
      for (let i = 0; i < 6; i++) await round();
      const before = memory.buffer.byteLength;
      for (let i = 0; i < 14; i++) await round();
      console.log(JSON.stringify({ before, after: memory.buffer.byteLength }));`;
    const out = execFileSync(
      process.execPath,
      ["--input-type=module", "-e", script, join(dir, "model.bundle"), join(dir, "photo.png")],
      { encoding: "utf8" },
    );
    const { before, after } = JSON.parse(out.trim().split("\n").at(-1));
    // The memory only grows (its size is the allocator's high-water mark, which settles within
    // ten rounds or so: 98 -> 115 MB, then flat); holding each reconstruction's core there grew
    // it ~6 MB a round for good (65 MB over 10), with no collection in between.
    const grew = (after - before) / 2 ** 20;
    assert.ok(grew < 24, `the wasm memory grew ${grew.toFixed(1)} MB over 14 reconstructions and edits`);
  } finally {
    rmSync(dir, { recursive: true, force: true });
  }
});

test("a freed instance says so", async () => {
  const other = await Smirk.load(bundle);
  other.free();
  await assert.rejects(() => other.reconstruct(photoBytes()), /freed/);
  other.free();
});

test("without a bundle, load gives the open default shipped in the package, at its image size", async () => {
  const s = await Smirk.load();
  try {
    assert.match(s.manifest.weights.name, /open default/);
    // What a developer reads first: a short name, and that it is non-commercial.
    assert.ok(s.model.name.length <= 40, s.model.name);
    assert.match(s.model.licence, /^non-commercial research use only/);
    assert.equal(s.model.nonCommercial, true);
    assert.equal(s.model.isDefault, true);
    assert.match(s.model.source, /smirk-trainer/);
    assert.equal(s.imageSize, s.manifest.image_size);
    const r = await s.reconstruct(photoBytes());
    assert.equal(r.render.width, s.imageSize);
    assert.equal(r.synth.width, s.imageSize);
    assert.ok(r.params.expression.every(Number.isFinite));
    // Mirror averaging: off by default, then a second read of the mirrored crop moves the fit.
    assert.equal(s.mirrorAverage, false);
    s.mirrorAverage = true;
    assert.equal(s.mirrorAverage, true);
    const m = await s.reconstruct(photoBytes());
    assert.notDeepEqual(m.params.expression, r.params.expression);
    assert.ok(m.params.expression.every(Number.isFinite));
    assert.throws(() => (s.mirrorAverage = "yes"), /mirrorAverage: expected true or false/);
    s.mirrorAverage = false;
    assert.deepEqual((await s.reconstruct(photoBytes())).params, r.params);
    // Test-time views: 1 by default; 5 reads moved crops and averages them; a count with no
    // preset is an Error naming the presets, and the instance keeps its views.
    assert.equal(s.views, 1);
    s.views = 5;
    assert.equal(s.views, 5);
    const v = await s.reconstruct(photoBytes());
    assert.notDeepEqual(v.params.expression, r.params.expression);
    assert.ok(v.params.cam.every(Number.isFinite));
    assert.throws(() => (s.views = 4), /the presets are \[1, 3, 5, 7, 9\]/);
    assert.throws(() => (s.views = 0), /views: expected 1, 3, 5, 7 or 9/);
    assert.throws(() => (s.views = "5"), /views: expected 1, 3, 5, 7 or 9/);
    assert.equal(s.views, 5);
    s.views = 1;
    assert.deepEqual((await s.reconstruct(photoBytes())).params, r.params);
    // Test-time fitting: off by default; with landmarks it runs and lowers their error; with a
    // box it is skipped with a warning; a bad step count is an Error and the setting stays.
    assert.equal(s.fit, 0);
    assert.equal(r.fit, null);
    const l = new Float32Array(478 * 2);
    for (let i = 0; i < 478; i++) {
      const a = (2 * Math.PI * i) / 478;
      l[2 * i] = 128 + 50 * Math.cos(a);
      l[2 * i + 1] = 130 + 65 * Math.sin(a);
    }
    s.fit = 5;
    assert.equal(s.fit, 5);
    const f = await s.reconstruct(photoBytes(), { landmarks: l });
    assert.ok(f.fit.steps >= 1 && f.fit.steps <= 5, JSON.stringify(f.fit));
    assert.ok(f.fit.errorAfterPx <= f.fit.errorBeforePx, JSON.stringify(f.fit));
    assert.equal(typeof f.fit.kept, "boolean");
    assert.ok(f.timings.fit >= 0);
    const boxed = await s.reconstruct(photoBytes(), { box: [20, 20, 200, 200] });
    assert.equal(boxed.fit, null);
    assert.ok(boxed.warnings.some((w) => /fit skipped/.test(w)), boxed.warnings.join("; "));
    assert.throws(() => (s.fit = -1), /fit: expected a whole number of steps/);
    assert.throws(() => (s.fit = 1000), /at most 200/);
    assert.equal(s.fit, 5);
    s.fit = 0;
  } finally {
    s.free();
  }
});
