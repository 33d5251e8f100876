// The smallest app over smirk-wasm: load the open default, reconstruct an uploaded photo, draw
// the mesh render on it, open the jaw and draw the edited photo. Its results are also left in
// `document.body.dataset` for the end-to-end test (tests/package/web-app.test.mjs).

import { Smirk } from "smirk-wasm";

const $ = (id) => document.getElementById(id);

function draw(canvas, picture) {
  canvas.width = picture.width;
  canvas.height = picture.height;
  canvas.getContext("2d").putImageData(picture, 0, 0);
}

function fail(e) {
  $("status").textContent = `error: ${e.message}`;
  document.body.dataset.error = e.message;
}

try {
  const smirk = await Smirk.load(); // the open default, shipped in the package
  $("model").textContent = `${smirk.model.name} (${smirk.model.licence}) on ${smirk.backend}`;
  document.body.dataset.ready = smirk.backend;
  $("photo").disabled = false;
  $("photo").addEventListener("change", async (event) => {
    const file = event.target.files?.[0];
    if (!file) return;
    try {
      $("status").textContent = "reconstructing…";
      const rec = await smirk.reconstruct(file); // no landmarks: the whole photo, then a self-crop
      draw($("overlay"), rec.overlay);
      $("status").textContent = "editing…";
      const edit = await smirk.edit(rec, { jaw: 0.3 });
      draw($("edited"), edit.photo);
      $("status").textContent = `done in ${Math.round(rec.timings.total + edit.timings.total)} ms`;
      document.body.dataset.result = JSON.stringify({
        width: rec.overlay.width,
        height: rec.overlay.height,
        jaw: edit.params.jaw[0],
        expression: Array.from(rec.params.expression.slice(0, 3)),
        editedWidth: edit.photo.width,
      });
    } catch (e) {
      fail(e);
    }
  });
} catch (e) {
  fail(e);
}
