// rec.blendshapes in Node: ARKit's 52 scores (name → [0, 1]) when the bundle has a fitted map,
// null when it has none, on reconstructions and edits alike. The open default (the package's
// models/), or $SMIRK_ARKIT_BUNDLE (e.g. a bundle `smirk blendshapes` wrote). Run with
// `node --test pkg/test/` (scripts/test-wasm.sh).

import { test, before } from "node:test";
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";
import { Smirk } from "../index.js";

const shared = process.env.SMIRK_SHARED ?? fileURLToPath(new URL("../../../shared/", import.meta.url));
const photo = () => new Uint8Array(readFileSync(`${shared}/assets/smirk/samples/test_image2.png`));
const source = process.env.SMIRK_ARKIT_BUNDLE ? new Uint8Array(readFileSync(process.env.SMIRK_ARKIT_BUNDLE)) : undefined;

let smirk, rec;

before(async () => {
  smirk = await Smirk.load(source, { backend: "cpu" });
  rec = await smirk.reconstruct(photo());
});

test("reconstructions and edits carry the map's scores, or null without one", async () => {
  const map = smirk.manifest.arkit;
  const edited = await smirk.edit(rec, { jaw: 0.2 }, { photo: false });
  if (!map) {
    assert.equal(rec.blendshapes, null);
    assert.equal(edited.blendshapes, null);
    return;
  }
  for (const scores of [rec.blendshapes, edited.blendshapes]) {
    assert.deepEqual(Object.keys(scores), map.names);
    assert.equal(Object.keys(scores).length, 52);
    assert.ok("jawOpen" in scores && "tongueOut" in scores && !("_neutral" in scores));
    for (const [name, s] of Object.entries(scores)) {
      assert.ok(typeof s === "number" && s >= 0 && s <= 1, `${name}: ${s}`);
    }
  }
});
