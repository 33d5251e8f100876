// Two builds of the package on the same bundle and photo: the largest relative difference of each
// parameter group of `reconstruct` (rule of the fixtures: max |a - b| / max(1, max |a|)), and of
// the translator pictures of `reconstruct` and `edit` in 8-bit levels.
//   node compare.mjs ../../out/bench/pkg-scalar ../../pkg BUNDLE IMAGE LANDMARKS.json
import { readFileSync } from "node:fs";
import { pathToFileURL } from "node:url";
const [a, b, bundle, image, lm] = process.argv.slice(2);
if (!lm) throw new Error("usage: compare.mjs PKG_A PKG_B BUNDLE IMAGE LANDMARKS.json");
const landmarks = Float32Array.from(JSON.parse(readFileSync(lm, "utf8")).flat());
const res = [];
for (const p of [a, b]) {
  const { Smirk } = await import(pathToFileURL(`${p}/index.js`).href + `?${res.length}`);
  const s = await Smirk.load(new Uint8Array(readFileSync(bundle)));
  const rec = await s.reconstruct(new Uint8Array(readFileSync(image)), { landmarks });
  const ed = await s.edit(rec, { jaw: 0.3 });
  res.push({ params: rec.params, synth: rec.synth.data, edit: ed.synth.data });
}
for (const k of Object.keys(res[0].params)) {
  const x = res[0].params[k], y = res[1].params[k];
  let d = 0, m = 1; for (let i = 0; i < x.length; i++) { d = Math.max(d, Math.abs(x[i] - y[i])); m = Math.max(m, Math.abs(x[i])); }
  console.log(`${k}: ${(d / m).toExponential(2)}`);
}
for (const k of ["synth", "edit"]) { let d = 0; const x = res[0][k], y = res[1][k]; for (let i = 0; i < x.length; i++) d = Math.max(d, Math.abs(x[i] - y[i])); console.log(`${k} picture: max |diff| ${d} (8-bit levels)`); }
