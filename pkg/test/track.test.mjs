// smirk.track in Node, on the open default model and test_image1.png: a still frame repeated is
// found and its smoothed parameters are its raw ones; smoothing off gives the raw read, which is
// the smoothed run's raw read too (the crops do not depend on the smoothing); a frame of another
// size, an abort and bad options; results that exportObj and (with `editable`) edit take; the
// instance reconstructing afterwards. Photos from ../shared (or $SMIRK_SHARED).

import { test, before } from "node:test";
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";
import { Smirk } from "../index.js";
import { decodeImage } from "../wasm/smirk.js";
import { shifted } from "../bench/frames.mjs";

const shared = process.env.SMIRK_SHARED ?? fileURLToPath(new URL("../../../shared/", import.meta.url));
const photoBytes = () => new Uint8Array(readFileSync(`${shared}/assets/smirk/samples/test_image1.png`));
const FIELDS = ["shape", "expression", "pose", "jaw", "eyelid", "cam"];

let smirk, photo;

before(async () => {
  smirk = await Smirk.load(undefined, { backend: "cpu" });
  const d = decodeImage(photoBytes());
  photo = { data: d.takeData(), width: d.width, height: d.height };
  d.free();
});

/** The top-left `w x h` of the photo. */
function cropped({ data, width }, w, h) {
  const out = new Uint8ClampedArray(w * h * 4);
  for (let y = 0; y < h; y++) out.set(data.subarray(4 * y * width, 4 * (y * width + w)), 4 * y * w);
  return { data: out, width: w, height: h };
}

function maxDiff(a, b) {
  let m = 0;
  for (const k of FIELDS) {
    assert.equal(a[k].length, b[k].length, k);
    for (let i = 0; i < a[k].length; i++) m = Math.max(m, Math.abs(a[k][i] - b[k][i]));
  }
  return m;
}

async function collect(frames, options) {
  const out = [];
  for await (const f of smirk.track(frames, options)) out.push(f);
  return out;
}

const panned = () => Array.from({ length: 6 }, (_, i) => shifted(photo, 2 * i, i));

/** 478 points on an ellipse around test_image1's face, as MediaPipe's normalised objects. */
const ellipse = () =>
  Array.from({ length: 478 }, (_, i) => {
    const a = (2 * Math.PI * i) / 478;
    return { x: (128 + 60 * Math.cos(a)) / 256, y: (130 + 80 * Math.sin(a)) / 256, z: 0 };
  });

test("a still frame repeated is found, and smoothing leaves a constant read as it is", async () => {
  // With the same landmarks each frame the crop, and so the read, is the same each frame.
  const l = ellipse();
  const frames = await collect(Array.from({ length: 5 }, () => ({ image: photo, landmarks: l })), {});
  assert.equal(frames.length, 5);
  frames.forEach((f, i) => {
    assert.equal(f.frame, i);
    assert.ok(Math.abs(f.time - i / 30) < 1e-9, `time ${f.time}`);
    assert.equal(f.found, true);
    assert.equal(f.vertices.length % 3, 0);
    assert.equal(f.landmarks.length, 2 * f.landmarkIndices.length);
    assert.equal(f.cropTransform.length, 9);
    assert.ok(Array.isArray(f.warnings));
    for (const k of FIELDS) assert.ok(f.params[k] instanceof Float32Array && f.rawParams[k] instanceof Float32Array, k);
    assert.ok(maxDiff(f.rawParams, frames[0].rawParams) < 1e-5, `frame ${i}: the raw read changed`);
    assert.ok(maxDiff(f.params, f.rawParams) < 1e-4, `frame ${i}: smoothed - raw = ${maxDiff(f.params, f.rawParams)}`);
  });
  // A lean result by default: no photo-sized pictures kept per frame.
  assert.equal(frames[0].overlay, undefined);
  assert.ok(frames[0].render.width > 0);
  if (frames[0].confidence !== undefined) assert.ok(frames[0].confidence > 0 && frames[0].confidence <= 1);
  // Without landmarks (the encoder's own crop, then the last frame's face) the face is found too.
  const selfCrop = await collect(Array(3).fill(photoBytes()), {});
  assert.deepEqual(selfCrop.map((f) => f.found), [true, true, true]);
});

test("smooth: false gives the raw read, which is the smoothed run's raw read too", async () => {
  const smoothed = await collect(panned(), { fps: 25 });
  const raw = await collect(panned(), { smooth: false, fps: 25 });
  assert.equal(raw.length, 6);
  let moved = 0;
  for (let i = 0; i < raw.length; i++) {
    assert.ok(Math.abs(raw[i].time - i / 25) < 1e-9);
    assert.ok(maxDiff(raw[i].params, raw[i].rawParams) < 1e-6, `frame ${i}`);
    assert.ok(maxDiff(smoothed[i].rawParams, raw[i].params) < 1e-4, `frame ${i}: the reads differ`);
    moved = Math.max(moved, maxDiff(smoothed[i].params, smoothed[i].rawParams));
  }
  // The face moves, so the filter lags it somewhere.
  assert.ok(moved > 1e-4, `smoothed == raw on a moving face (${moved})`);
  // Stronger smoothing lags more.
  const heavy = await collect(panned(), { smooth: { minCutoff: 0.05, beta: 0 }, fps: 25 });
  const lag = (run) => Math.abs(run.at(-1).params.cam[1] - run.at(-1).rawParams.cam[1]);
  assert.ok(lag(heavy) >= lag(smoothed), `heavy ${lag(heavy)} < default ${lag(smoothed)}`);
});

test("{ image, time, landmarks } frames: their times and landmarks are used", async () => {
  const l = ellipse();
  async function* frames() {
    yield { image: photo, time: 1.0, landmarks: l };
    yield { image: photo, time: 1.5, landmarks: { faceLandmarks: [l] } };
  }
  const got = await collect(frames(), {});
  assert.deepEqual(got.map((f) => f.time), [1.0, 1.5]);
  const still = await smirk.reconstruct(photo, { landmarks: l });
  for (let k = 0; k < 9; k++) assert.ok(Math.abs(got[0].cropTransform[k] - still.cropTransform[k]) < 1e-4, `crop ${k}`);
  await assert.rejects(
    collect([{ image: photo, time: 2 }, { image: photo, time: 1 }], {}),
    (e) => e instanceof Error && /time/.test(e.message),
  );
});

test("a frame of another size rejects with an Error, after the earlier frames", async () => {
  const got = [];
  const frames = [photo, shifted(photo, 1, 0), cropped(photo, 200, 180), photo];
  await assert.rejects(
    (async () => {
      for await (const f of smirk.track(frames)) got.push(f);
    })(),
    (e) => {
      assert.ok(e instanceof Error);
      assert.match(e.message, /frame 2/);
      assert.match(e.message, /200x180/);
      return true;
    },
  );
  assert.equal(got.length, 2);
  // Frames yielded before the error stay whole.
  assert.equal(got[1].found, true);
  assert.match(smirk.exportObj(got[1]), /^v /m);
});

test("an AbortSignal stops after the current frame", async () => {
  const ac = new AbortController();
  const progress = [];
  const got = [];
  for await (const f of smirk.track(Array(10).fill(photo), { signal: ac.signal, onProgress: (p) => progress.push(p) })) {
    got.push(f);
    if (f.frame === 1) ac.abort();
  }
  assert.equal(got.length, 2);
  assert.deepEqual(progress.map((p) => p.frame), [0, 1]);
  const already = new AbortController();
  already.abort();
  assert.deepEqual(await collect([photo], { signal: already.signal }), []);
});

test("bad options are Errors at the call, naming the option", async () => {
  const throws = (options, re) => assert.throws(() => smirk.track([photo], options), (e) => e instanceof Error && re.test(e.message));
  throws({ smooth: { beta: -1 } }, /beta/);
  throws({ smooth: { minCutoff: 0 } }, /min_cutoff/);
  throws({ smooth: { minCutoff: NaN } }, /minCutoff/);
  throws({ smooth: { fast: 1 } }, /fast/);
  throws({ smooth: "yes" }, /smooth/);
  throws({ fps: 0 }, /fps/);
  throws({ signal: {} }, /signal/);
  throws({ onProgress: 3 }, /onProgress/);
  assert.throws(() => smirk.track(null), /frames/);
  await assert.rejects(collect([{ image: photo, time: NaN }], {}), /time/);
});

test("results are objects exportObj takes, and with editable: true edit takes them", async () => {
  const [lean] = await collect([photo], {});
  assert.match(smirk.exportObj(lean), /^v /m);
  await assert.rejects(smirk.edit(lean, {}), /not a reconstruction/);
  const [full] = await collect([photo], { editable: true });
  assert.ok(full.overlay.width === photo.width);
  const e = await smirk.edit(full, { "expression.0": 1 });
  assert.ok(e.vertices.length === full.vertices.length);
});

test("the instance still reconstructs after all that", async () => {
  const rec = await smirk.reconstruct(photoBytes());
  assert.equal(rec.landmarks.length, 2 * rec.landmarkIndices.length);
  assert.deepEqual(rec.warnings, []);
});
