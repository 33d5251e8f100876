// exportGlb in Node on the open default (the package's models/): the GLB header (magic, version,
// length), the JSON chunk parses and says what the file holds, and bad options are Errors.
// Run with `node --test pkg/test/` (scripts/test-wasm.sh).

import { test, before } from "node:test";
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";
import { Smirk } from "../index.js";

const shared = process.env.SMIRK_SHARED ?? fileURLToPath(new URL("../../../shared/", import.meta.url));
const photo = () => new Uint8Array(readFileSync(`${shared}/assets/smirk/samples/test_image2.png`));

let smirk, rec;

before(async () => {
  smirk = await Smirk.load(undefined, { backend: "cpu" });
  rec = await smirk.reconstruct(photo());
});

/** The GLB's header fields and its JSON chunk, parsed. */
function parse(glb) {
  const view = new DataView(glb.buffer, glb.byteOffset, glb.byteLength);
  const magic = new TextDecoder().decode(glb.subarray(0, 4));
  const jsonLength = view.getUint32(12, true);
  const chunk = new TextDecoder().decode(glb.subarray(16, 20));
  const json = JSON.parse(new TextDecoder().decode(glb.subarray(20, 20 + jsonLength)));
  return { magic, version: view.getUint32(4, true), length: view.getUint32(8, true), chunk, jsonLength, json };
}

test("exportGlb writes a GLB whose JSON says mesh, morph targets and skin", () => {
  const glb = smirk.exportGlb(rec);
  assert.ok(glb instanceof Uint8Array);
  const g = parse(glb);
  assert.equal(g.magic, "glTF");
  assert.equal(g.version, 2);
  assert.equal(g.length, glb.length);
  assert.equal(g.chunk, "JSON");
  assert.equal(g.jsonLength % 4, 0);
  const prim = g.json.meshes[0].primitives[0];
  const names = g.json.meshes[0].extras.targetNames;
  assert.equal(prim.targets.length, rec.params.expression.length + 2);
  assert.deepEqual(names.slice(-2), ["eyelid.0", "eyelid.1"]);
  assert.equal(g.json.meshes[0].weights.length, names.length);
  assert.ok(Math.abs(g.json.meshes[0].weights[0] - rec.params.expression[0]) < 1e-6);
  assert.equal(g.json.accessors[prim.attributes.POSITION].count, rec.vertices.length / 3);
  assert.equal(g.json.skins[0].joints.length, 5);
});

test("exportGlb keeps the strongest targets and can leave the head unturned", () => {
  const g = parse(smirk.exportGlb(rec, { targets: 4, globalPose: false }));
  assert.equal(g.json.meshes[0].primitives[0].targets.length, 6);
  assert.deepEqual(g.json.nodes[0].rotation, [0, 0, 0, 1]);
});

test("exportGlb refuses bad input with an Error", () => {
  assert.throws(() => smirk.exportGlb({}), /exportGlb/);
  assert.throws(() => smirk.exportGlb(rec, { targets: -1 }), /targets/);
  const params = { ...rec.params, jaw: Float32Array.of(Number.NaN, 0, 0) };
  assert.throws(() => smirk.exportGlb({ ...rec, params }), /params|jaw/);
  assert.ok(smirk.exportGlb(rec).length > 0, "still works after the errors");
});

test("exportGlbAnimation writes the found frames as one animation", () => {
  const jaw = (j) => ({ ...rec.params, jaw: Float32Array.of(j, 0, 0) });
  const frames = [
    { time: 0, found: true, params: jaw(0) },
    { time: 0.5, found: false, params: jaw(0.9) },
    { time: 1, found: true, params: jaw(0.3) },
  ];
  const g = parse(smirk.exportGlbAnimation(frames));
  assert.equal(g.magic, "glTF");
  assert.equal(g.json.animations.length, 1);
  const sampler = g.json.animations[0].samplers[0];
  const input = g.json.accessors[sampler.input];
  assert.equal(input.count, 2, "the lost frame is left out");
  assert.deepEqual([input.min[0], input.max[0]], [0, 1]);
  assert.throws(() => smirk.exportGlbAnimation([]), /no frame/);
  assert.throws(() => smirk.exportGlbAnimation([{ found: true, params: rec.params }]), /time/);
  assert.throws(() => smirk.exportGlbAnimation([{ time: 1, params: rec.params }, { time: 0, params: rec.params }]), /animation|time/);
});
