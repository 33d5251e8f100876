// The SMIRK demo page: load a bundle, find the face in a photo, reconstruct, edit the expression.
// Plain ES module; the smirk package is served from ./pkg/, MediaPipe from ./vendor/ (both put in
// place by scripts/build-www.sh).

import { MeshViewer } from "./viewer.js";
import { detectFace } from "./landmarker.js";
import { showFaceReadout } from "./readout.js";
import { showBackend, showModelFacts } from "./model-info.js";
import { dots, download, downloadPicture, drawPicture, drawRenderOnPhoto, toImageData } from "./pictures.js";
import { setUpOwnWeights } from "./own-weights.js";
import { setUpVideo } from "./video.js";

const $ = (id) => document.getElementById(id);
const query = new URLSearchParams(location.search);
const DEFAULT_BUNDLE = "models/default.bundle";
const MAX_SIDE = 2048; // photos are scaled down to this, which keeps the crop and overlay quick
const N_EXPRESSION_SLIDERS = 10;
const EDIT_DEBOUNCE_MS = 60;
const FIT_STEPS = 5; // test-time fitting on MediaPipe's landmarks: ~3 ms natively, a few times that in wasm

const app = {
  Smirk: null,
  smirk: null,
  source: query.get("bundle") || DEFAULT_BUNDLE, // URL string or bundle bytes
  backend: ["auto", "webgpu", "cpu"].includes(query.get("backend")) ? query.get("backend") : "auto",
  photo: null, // canvas holding the photo at the size it is reconstructed at
  photoName: "photo",
  mpLandmarks: null, // MediaPipe 478 x 2, photo pixels
  mpFace: null, // MediaPipe FaceLandmarker's reading: { landmarks, blendshapes, headPose }
  faceInput: null, // { landmarks } | { box } | {} — what the last reconstruction used
  rec: null,
  lastEdit: null,
  timings: { load: null, reconstruct: null, edit: null },
  warming: Promise.resolve(), // the loaded model's warm-up run (never rejects)
  ownBundle: null,
  boxMode: false,
  dragBox: null,
  editGen: 0,
  editing: false,
  editPending: false,
  editTimer: 0,
  reconstructions: 0, // how many have finished, for the end-to-end test
};
globalThis.smirkDemo = app; // for the console and the end-to-end test

const viewer = new MeshViewer($("mesh3d"));

// ---------------------------------------------------------------- errors and state

function showError(err, context) {
  const box = $("errors");
  const msg = err instanceof Error ? err.message : String(err);
  const p = document.createElement("p");
  p.textContent = context ? `${context}: ${msg}` : msg;
  if (box.hidden) {
    box.replaceChildren();
    const close = document.createElement("button");
    close.type = "button";
    close.textContent = "dismiss";
    close.onclick = () => { box.hidden = true; box.replaceChildren(); };
    box.append(close);
  }
  box.append(p);
  box.hidden = false;
  document.body.dataset.errors = String(box.querySelectorAll("p").length);
}

window.addEventListener("error", (e) => showError(e.error || e.message, "unexpected error"));
window.addEventListener("unhandledrejection", (e) => showError(e.reason, "unexpected error"));

function setState(s) { document.body.dataset.state = s; }

/** Lets the browser paint (a status line, a busy mark) before a long synchronous wasm call. */
function nextPaint() {
  return new Promise((resolve) => {
    const t = setTimeout(resolve, 100); // rAF does not fire in a hidden tab
    requestAnimationFrame(() => setTimeout(() => { clearTimeout(t); resolve(); }, 0));
  });
}
function faceStatus(text) { $("face-status").textContent = text; }

// ---------------------------------------------------------------- pictures

function drawPhoto() {
  const canvas = $("photo");
  const { photo, rec } = app;
  if (!photo) return;
  canvas.width = photo.width;
  canvas.height = photo.height;
  const ctx = canvas.getContext("2d");
  // After an edit: the edited photo, with the edited mesh's render and landmarks on it.
  const edit = rec && app.lastEdit;
  if (edit?.photo) ctx.putImageData(toImageData(edit.photo), 0, 0);
  else if (rec && !edit && $("show-overlay").checked) ctx.putImageData(toImageData(rec.overlay), 0, 0);
  else ctx.drawImage(photo, 0, 0);
  if (edit && $("show-overlay").checked) drawRenderOnPhoto(ctx, edit.render, rec.cropTransform);
  const r = Math.max(1.5, photo.width / 350);
  if ($("show-landmarks").checked) {
    if (app.mpLandmarks && (!rec || app.faceInput?.landmarks)) dots(ctx, app.mpLandmarks, r * 0.7, "#19c3ff");
    if (rec) dots(ctx, (edit || rec).landmarks, r, "#ff3d7f");
  }
  const box = app.dragBox || (app.faceInput && app.faceInput.box);
  if (box) {
    ctx.save();
    ctx.lineWidth = Math.max(2, photo.width / 300);
    ctx.setLineDash([ctx.lineWidth * 4, ctx.lineWidth * 3]);
    ctx.strokeStyle = "#ffd400";
    ctx.strokeRect(box[0], box[1], box[2], box[3]);
    ctx.restore();
  }
}

function showPictures(p) {
  drawPicture($("render"), p.render);
  drawPicture($("masked"), p.masked);
  drawPicture($("synth"), p.synth);
  const synth = $("synth");
  synth.dataset.version = String(Number(synth.dataset.version) + 1);
}

// ---------------------------------------------------------------- timings

function showTimings() {
  const body = $("timings-table").tBodies[0];
  body.replaceChildren();
  const groups = [["load", "loading the bundle"], ["reconstruct", "reconstruction"], ["edit", "last edit"]];
  for (const [key, title] of groups) {
    const t = app.timings[key];
    if (!t) continue;
    const head = body.insertRow();
    head.className = "group";
    head.insertCell().textContent = title;
    head.insertCell();
    for (const [stage, ms] of Object.entries(t)) {
      const row = body.insertRow();
      row.insertCell().textContent = stage;
      row.insertCell().textContent = Number(ms).toFixed(1);
    }
  }
}

// ---------------------------------------------------------------- the model

async function loadModel(source) {
  setState("loading-model");
  const progress = $("progress");
  const label = $("progress-label");
  progress.value = 0;
  label.textContent = "Loading model…";
  for (const b of document.querySelectorAll("#backend-apply, #own-convert")) b.disabled = true;
  const t0 = performance.now();
  try {
    if (!app.Smirk) {
      let mod;
      try {
        mod = await import("./pkg/index.js");
      } catch (e) {
        throw new Error(`the smirk package is missing from pkg/ (${e.message}); start the page with scripts/serve-demo.sh`);
      }
      app.Smirk = mod.Smirk || mod.default;
    }
    const inst = await app.Smirk.load(source, {
      backend: app.backend,
      onProgress: (fraction, stage) => {
        progress.value = fraction;
        label.textContent = `${stage || "loading"} ${Math.round(fraction * 100)}%`;
      },
    });
    await app.warming; // the old model may still be warming up
    if (app.smirk) app.smirk.free();
    inst.mirrorAverage = $("mirror-average").checked;
    inst.views = Number($("views").value);
    app.smirk = inst;
    app.source = source;
    progress.value = 1;
    label.textContent = "Model loaded";
    showBackend(inst);
    // A WebGPU model that fails on the GPU moves to the CPU by itself: say so.
    inst.addEventListener?.("fallback", () => showBackend(inst));
    showModelFacts(inst);
    app.timings.load = { "load (wall)": performance.now() - t0 };
    showTimings();
    setState("ready");
    // The model runs once on a blank picture while the page waits for a photo, so that the
    // first photo's reconstruction does not pay for compiling the wasm code (or the shaders).
    app.warming = inst.warmUp().then(
      (ms) => {
        if (app.smirk === inst) app.timings.load["warm-up (in the background)"] = ms;
        showTimings();
      },
      (e) => console.warn("smirk demo: the warm-up run failed:", e),
    );
    if (app.photo && app.faceInput) await reconstruct(app.faceInput);
  } catch (e) {
    label.textContent = "Model not loaded";
    showError(e, `loading the model (backend ${app.backend})`);
    if (app.backend === "webgpu" && app.Smirk) {
      // WebGPU asked for but not to be had: say so, and carry on on the CPU
      app.backend = "cpu";
      $("backend-select").value = "cpu";
      showError("loading on the CPU backend instead", "WebGPU");
      setTimeout(() => loadModel(source), 0);
      return;
    }
    setState(app.smirk ? "ready" : "no-model");
  } finally {
    for (const b of document.querySelectorAll("#backend-apply, #own-convert")) b.disabled = false;
  }
}

// ---------------------------------------------------------------- photo → face → reconstruction

async function openPhoto(file) {
  if (!file) return;
  if (file.type && !file.type.startsWith("image/")) {
    showError(`${file.name} is not an image (${file.type})`, "opening the photo");
    return;
  }
  let bitmap;
  try {
    bitmap = await createImageBitmap(file);
  } catch (e) {
    showError(`${file.name} could not be decoded as an image`, "opening the photo");
    return;
  }
  const scale = Math.min(1, MAX_SIDE / Math.max(bitmap.width, bitmap.height));
  const c = document.createElement("canvas");
  c.width = Math.max(1, Math.round(bitmap.width * scale));
  c.height = Math.max(1, Math.round(bitmap.height * scale));
  c.getContext("2d").drawImage(bitmap, 0, 0, c.width, c.height);
  bitmap.close();
  app.photo = c;
  app.photoName = file.name.replace(/\.[^.]*$/, "") || "photo";
  app.mpLandmarks = null;
  app.mpFace = null;
  app.faceInput = null;
  app.rec = null;
  showFaceReadout(null, null);
  app.dragBox = null;
  setBoxMode(false);
  clearResults();
  drawPhoto();
  $("box-draw").disabled = false;
  $("box-whole").disabled = false;
  await findFace();
}

async function findFace() {
  setState("detecting");
  faceStatus("Looking for a face (MediaPipe FaceLandmarker)…");
  await nextPaint();
  const t0 = performance.now();
  let face;
  try {
    face = await detectFace(app.photo);
  } catch (e) {
    showError(e, "face detection (MediaPipe FaceLandmarker)");
    faceStatus(`Face detection could not run here (${e.message}). Drag a box around the face on the photo, or use the whole photo.`);
    setBoxMode(true);
    setState("need-box");
    return;
  }
  const detectMs = performance.now() - t0;
  if (!face) {
    faceStatus("No face found. Drag a box around the face on the photo, or use the whole photo.");
    setBoxMode(true);
    setState("need-box");
    return;
  }
  app.mpFace = face;
  app.mpLandmarks = face.landmarks;
  drawPhoto();
  showFaceReadout(face, null);
  faceStatus(`Face found: 478 MediaPipe landmarks (${detectMs.toFixed(0)} ms).`);
  const timings = face.startMs == null ? {} : { "FaceLandmarker start (first photo)": face.startMs };
  await reconstruct({ landmarks: face.landmarks }, { ...timings, "face detection (MediaPipe)": detectMs - (face.startMs ?? 0) });
}

async function reconstruct(input, extraTimings = {}) {
  if (!app.smirk) {
    showError("the model is not loaded yet", "reconstructing");
    return;
  }
  setState("reconstructing");
  setBoxMode(false);
  const how = input.landmarks ? "from the landmarks" : input.box ? "from the box" : "from the whole photo";
  faceStatus(`Reconstructing ${how}…`);
  await app.warming; // one call on the model at a time
  document.body.dataset.face = input.landmarks ? "landmarks" : input.box ? "box" : "whole";
  // Fit the face model to the landmarks whenever MediaPipe found the face (a box has none).
  app.smirk.fit = input.landmarks && $("fit").checked ? FIT_STEPS : 0;
  const t0 = performance.now();
  try {
    await nextPaint();
    const image = app.photo.getContext("2d", { willReadFrequently: true }).getImageData(0, 0, app.photo.width, app.photo.height);
    const rec = await app.smirk.reconstruct(image, input);
    const wall = performance.now() - t0;
    app.rec = rec;
    app.reconstructions++;
    app.faceInput = input;
    app.lastEdit = null;
    app.editGen++;
    drawPhoto();
    showPictures(rec);
    viewer.setMesh(rec.vertices, rec.faces);
    buildSliders(rec.params);
    showFaceReadout(app.mpFace, rec);
    app.timings.reconstruct = { ...extraTimings, ...rec.timings, "reconstruct (wall)": wall };
    app.timings.edit = null;
    showTimings();
    const warn = $("warnings");
    warn.replaceChildren(...(rec.warnings || []).map((w) => Object.assign(document.createElement("li"), { textContent: w })));
    for (const id of ["dl-obj", "dl-glb", "dl-png", "dl-overlay", "reset", "neutral"]) $(id).disabled = false;
    const fitted = rec.fit?.kept
      ? ` Fitted to the landmarks: ${rec.fit.errorBeforePx.toFixed(1)} → ${rec.fit.errorAfterPx.toFixed(1)} px off on average (${(rec.timings.fit ?? 0).toFixed(0)} ms).`
      : "";
    faceStatus(`Reconstructed ${how} in ${wall.toFixed(0)} ms.` + fitted + (input.landmarks ? "" : " Drag a new box to try another crop."));
    setState("reconstructed");
  } catch (e) {
    showError(e, "reconstructing");
    faceStatus("Reconstruction failed; try another box or photo.");
    setBoxMode(true);
    setState(app.rec ? "reconstructed" : "need-box");
  }
}

function clearResults() {
  for (const id of ["render", "masked", "synth"]) drawPicture($(id), null);
  $("sliders").replaceChildren(Object.assign(document.createElement("p"), { className: "status", textContent: "Reconstructing…" }));
  for (const id of ["dl-obj", "dl-glb", "dl-png", "dl-overlay", "reset", "neutral"]) $(id).disabled = true;
  viewer.vertices = null;
  viewer.clear();
}

// ---------------------------------------------------------------- the face box fallback

function setBoxMode(on) {
  app.boxMode = on;
  $("photo").classList.toggle("boxing", on);
  $("box-draw").classList.toggle("active", on);
}

function photoPoint(e) {
  const canvas = $("photo");
  const r = canvas.getBoundingClientRect();
  return [
    Math.min(canvas.width, Math.max(0, ((e.clientX - r.left) * canvas.width) / r.width)),
    Math.min(canvas.height, Math.max(0, ((e.clientY - r.top) * canvas.height) / r.height)),
  ];
}

{
  const canvas = $("photo");
  let start = null;
  canvas.addEventListener("pointerdown", (e) => {
    if (!app.boxMode || !app.photo) return;
    start = photoPoint(e);
    canvas.setPointerCapture(e.pointerId);
    e.preventDefault();
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!start) return;
    const p = photoPoint(e);
    app.dragBox = [Math.min(start[0], p[0]), Math.min(start[1], p[1]), Math.abs(p[0] - start[0]), Math.abs(p[1] - start[1])];
    drawPhoto();
  });
  const finish = () => {
    if (!start) return;
    start = null;
    const box = app.dragBox;
    app.dragBox = null;
    if (!box || box[2] < 8 || box[3] < 8) {
      drawPhoto();
      return;
    }
    reconstruct({ box: box.map((v) => Math.round(v)) });
  };
  canvas.addEventListener("pointerup", finish);
  canvas.addEventListener("pointercancel", finish);
}

$("box-draw").onclick = () => {
  setBoxMode(!app.boxMode);
  if (app.boxMode) faceStatus("Drag a box around the face on the photo.");
};
$("box-whole").onclick = () => reconstruct({});
$("show-overlay").onchange = drawPhoto;
$("show-landmarks").onchange = drawPhoto;
$("mirror-average").onchange = async () => {
  if (!app.smirk) return;
  app.smirk.mirrorAverage = $("mirror-average").checked;
  if (app.photo && app.faceInput) await reconstruct(app.faceInput);
};
$("fit").onchange = async () => {
  if (app.photo && app.faceInput?.landmarks) await reconstruct(app.faceInput);
};
$("views").onchange = async () => {
  if (!app.smirk) return;
  app.smirk.views = Number($("views").value);
  if (app.photo && app.faceInput) await reconstruct(app.faceInput);
};

// ---------------------------------------------------------------- sliders and live edits

function sliderSpec(params) {
  const specs = [
    { key: "jaw", index: 0, label: "jaw opening", min: -0.1, max: 0.6, value: params.jaw[0] },
    { key: "eyelid", index: 0, label: "left eyelid", min: 0, max: 1, value: params.eyelid[0] },
    { key: "eyelid", index: 1, label: "right eyelid", min: 0, max: 1, value: params.eyelid[1] },
  ];
  const n = Math.min(N_EXPRESSION_SLIDERS, params.expression.length);
  for (let i = 0; i < n; i++) {
    specs.push({ key: "expression", index: i, label: `expression ${i + 1}`, min: -3, max: 3, value: params.expression[i] });
  }
  for (const s of specs) { // widen a range that does not hold the reconstructed value
    const pad = 0.1 * (s.max - s.min);
    if (s.value < s.min) s.min = Math.floor((s.value - pad) * 10) / 10;
    if (s.value > s.max) s.max = Math.ceil((s.value + pad) * 10) / 10;
  }
  return specs;
}

function buildSliders(params) {
  const box = $("sliders");
  box.replaceChildren();
  app.sliderSpecs = sliderSpec(params);
  app.sliderSpecs.forEach((s, i) => {
    const row = document.createElement("div");
    row.className = "slider";
    const id = `slider-${s.key}-${s.index}`;
    const label = Object.assign(document.createElement("label"), { htmlFor: id, textContent: s.label });
    const input = Object.assign(document.createElement("input"), {
      type: "range", id, min: String(s.min), max: String(s.max), step: "0.01", value: String(s.value),
    });
    input.dataset.key = `${s.key}.${s.index}`;
    input.dataset.i = String(i);
    const out = document.createElement("output");
    out.htmlFor = id;
    out.textContent = s.value.toFixed(2);
    input.addEventListener("input", () => {
      out.textContent = Number(input.value).toFixed(2);
      scheduleEdit();
    });
    row.append(label, input, out);
    box.append(row);
  });
  app.neutral = false;
}

function setSliders(valueOf) {
  for (const input of $("sliders").querySelectorAll("input[type=range]")) {
    const s = app.sliderSpecs[Number(input.dataset.i)];
    input.value = String(valueOf(s));
    input.nextElementSibling.textContent = Number(input.value).toFixed(2);
  }
}

/** The full edited parameter arrays: the reconstruction's, with the sliders' values in place. */
function collectChanges() {
  const p = app.rec.params;
  const expression = app.neutral ? new Float32Array(p.expression.length) : Float32Array.from(p.expression);
  const jaw = Float32Array.from(p.jaw);
  const eyelid = Float32Array.from(p.eyelid);
  const arrays = { expression, jaw, eyelid };
  for (const input of $("sliders").querySelectorAll("input[type=range]")) {
    const s = app.sliderSpecs[Number(input.dataset.i)];
    arrays[s.key][s.index] = Number(input.value);
  }
  return arrays;
}

function scheduleEdit() {
  clearTimeout(app.editTimer);
  app.editTimer = setTimeout(runEdit, EDIT_DEBOUNCE_MS);
}

async function runEdit() {
  if (!app.rec) return;
  if (app.editing) { // one edit at a time; the latest slider values run next
    app.editPending = true;
    return;
  }
  app.editing = true;
  $("edit-busy").hidden = false;
  setState("editing");
  try {
    do {
      app.editPending = false;
      const gen = app.editGen;
      const rec = app.rec;
      await nextPaint();
      const t0 = performance.now();
      const result = await app.smirk.edit(rec, collectChanges());
      if (gen !== app.editGen || rec !== app.rec) continue; // reset or a new photo meanwhile
      app.lastEdit = result;
      showPictures(result);
      drawPhoto();
      viewer.setMesh(result.vertices, rec.faces);
      app.timings.edit = { ...result.timings, "edit (wall)": performance.now() - t0 };
      showTimings();
    } while (app.editPending);
  } catch (e) {
    showError(e, "editing");
  } finally {
    app.editing = false;
    $("edit-busy").hidden = true;
    if (app.rec) setState("reconstructed");
  }
}

$("reset").onclick = () => {
  if (!app.rec) return;
  clearTimeout(app.editTimer);
  app.editGen++;
  app.editPending = false;
  app.neutral = false;
  setSliders((s) => s.value);
  app.lastEdit = null;
  showPictures(app.rec);
  drawPhoto();
  viewer.setMesh(app.rec.vertices, app.rec.faces);
};

$("neutral").onclick = () => {
  if (!app.rec) return;
  app.neutral = true;
  setSliders((s) => (s.key === "expression" || s.key === "jaw" ? 0 : s.value));
  scheduleEdit();
};

// ---------------------------------------------------------------- downloads

$("dl-obj").onclick = () => {
  try {
    download(new Blob([app.smirk.exportObj(app.rec)], { type: "text/plain" }), `${app.photoName}-smirk.obj`);
  } catch (e) {
    showError(e, "exporting the OBJ");
  }
};
$("dl-glb").onclick = () => {
  try {
    const glb = app.smirk.exportGlb({ ...app.rec, params: app.lastEdit?.params ?? app.rec.params });
    download(new Blob([glb], { type: "model/gltf-binary" }), `${app.photoName}-smirk.glb`);
  } catch (e) {
    showError(e, "exporting the glTF");
  }
};
$("dl-png").onclick = () => {
  if (app.lastEdit?.photo) return downloadPicture(app.lastEdit.photo, `${app.photoName}-smirk-edit.png`);
  const pic = app.rec.synth;
  if (!pic) return showError("this bundle has no neural renderer, so there is no re-render", "saving the PNG");
  downloadPicture(pic, `${app.photoName}-smirk-rerender.png`);
};
$("dl-overlay").onclick = () => downloadPicture(app.rec.overlay, `${app.photoName}-smirk-overlay.png`);

// ---------------------------------------------------------------- photo input

{
  const drop = $("drop");
  $("photo-input").addEventListener("change", (e) => {
    openPhoto(e.target.files[0]);
    e.target.value = "";
  });
  for (const ev of ["dragenter", "dragover"]) {
    drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.add("over"); });
  }
  for (const ev of ["dragleave", "drop"]) {
    drop.addEventListener(ev, () => drop.classList.remove("over"));
  }
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    const file = [...(e.dataTransfer?.files || [])].find((f) => !f.type || f.type.startsWith("image/"));
    if (file) openPhoto(file);
    else showError("drop an image file (PNG, JPEG, WebP)", "opening the photo");
  });
  // a photo dropped anywhere else on the page should not navigate away from it
  window.addEventListener("dragover", (e) => e.preventDefault());
  window.addEventListener("drop", (e) => e.preventDefault());
}

// ---------------------------------------------------------------- backend choice

$("backend-select").value = app.backend;
$("backend-apply").onclick = () => {
  app.backend = $("backend-select").value;
  const url = new URL(location.href);
  url.searchParams.set("backend", app.backend);
  history.replaceState(null, "", url);
  loadModel(app.source);
};

// ---------------------------------------------------------------- your own weights

setUpOwnWeights({ app, $, showError, loadModel, download });
setUpVideo({ app, $, showError, download });

// ---------------------------------------------------------------- start

loadModel(app.source);
