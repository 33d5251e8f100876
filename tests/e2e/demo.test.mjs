// End-to-end test of the demo page (www/) in Debian's chromium, driven by playwright-core.
// Expects the page served at SMIRK_E2E_URL (scripts/test-e2e.sh starts the server). Runs the same
// scenario twice: with WebGPU (chromium's SwiftShader adapter: --enable-unsafe-webgpu is what
// it takes here; lavapipe through --use-vulkan/--use-angle=vulkan gives no adapter in headless
// chromium) and forced to the CPU backend. On WebGPU it then destroys the GPU device and checks
// that the model falls back to the CPU and keeps working. The face is found by MediaPipe's
// FaceLandmarker (tasks-vision, vendored in www/vendor/); on the CPU run the test also takes its
// model away and checks that the page says so and falls back to a face box. Screenshots go to
// tests/e2e/artifacts/.

import { test } from "node:test";
import assert from "node:assert/strict";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, "../..");
const shared = process.env.SMIRK_SHARED || path.resolve(repo, "../shared");
const BASE = process.env.SMIRK_E2E_URL || "http://127.0.0.1:8080/";
const IMAGE = path.join(shared, "assets/smirk/samples/test_image2.png");
const ARTIFACTS = path.join(here, "artifacts");
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const TIMEOUT = Number(process.env.SMIRK_E2E_TIMEOUT_MS || 240000); // per long step; wasm on 2 cores is slow

const COMMON_FLAGS = [
  "--no-sandbox",
  "--disable-quic",
  "--no-first-run",
  "--disable-background-networking",
  "--disable-component-update",
  "--disable-sync",
];

const MODES = [
  {
    name: "webgpu",
    // "webgpu", not "auto": the only adapter here is SwiftShader, a software fallback adapter,
    // which "auto" leaves alone (slower than the CPU backend); checked below.
    query: "?backend=webgpu",
    flags: ["--enable-unsafe-webgpu", "--use-webgpu-adapter=swiftshader"],
  },
  { name: "cpu", query: "?backend=cpu", flags: ["--disable-gpu"] },
];

fs.mkdirSync(ARTIFACTS, { recursive: true });

/** Reads a canvas's pixels into a small summary: a hash and the spread of its values. */
async function canvasSummary(page, id) {
  return page.evaluate((id) => {
    const c = document.getElementById(id);
    const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
    let h = 2166136261, min = 255, max = 0;
    for (let i = 0; i < d.length; i++) {
      h = Math.imul(h ^ d[i], 16777619);
      if ((i & 3) !== 3) { min = Math.min(min, d[i]); max = Math.max(max, d[i]); }
    }
    return { hash: h >>> 0, spread: max - min, width: c.width, height: c.height };
  }, id);
}

/** Drags a box around the face in test_image2.png (256 px, the face in about x 30..220, y 20..235). */
async function dragFaceBox(page) {
  await page.locator("#photo").scrollIntoViewIfNeeded(); // page.mouse does not scroll
  const r = await page.locator("#photo").boundingBox();
  const px = (x, y) => [r.x + (x / 256) * r.width, r.y + (y / 256) * r.height];
  await page.mouse.move(...px(30, 20));
  await page.mouse.down();
  await page.mouse.move(...px(120, 120), { steps: 5 });
  await page.mouse.move(...px(222, 236), { steps: 5 });
  await page.mouse.up();
}

/** Console errors that are not the page's: TFLite (inside tasks-vision's wasm) prints this INFO
 * line to stderr, which emscripten sends to console.error. */
const BENIGN_CONSOLE_ERRORS = [/^INFO: Created TensorFlow Lite XNNPACK delegate for CPU\.$/];

async function waitState(page, states, timeout = TIMEOUT) {
  await page.waitForFunction(
    (states) => states.includes(document.body.dataset.state) || document.body.dataset.errors,
    states,
    { timeout, polling: 250 },
  );
  const errors = await page.locator("#errors p").allTextContents();
  assert.deepEqual(errors, [], `the page shows errors: ${errors.join(" | ")}`);
  return page.evaluate(() => document.body.dataset.state);
}

for (const mode of MODES) {
  test(`demo page end to end (${mode.name})`, { timeout: 6 * TIMEOUT }, async (t) => {
    const profile = fs.mkdtempSync(path.join(os.tmpdir(), "smirk-e2e-"));
    const context = await chromium.launchPersistentContext(profile, {
      executablePath: CHROMIUM,
      headless: true,
      args: [...COMMON_FLAGS, ...mode.flags],
      viewport: { width: 1280, height: 1400 },
      acceptDownloads: true,
    });
    const consoleErrors = [];
    const requested = []; // paths asked of the server
    const shot = (name) => page.screenshot({ path: path.join(ARTIFACTS, `${mode.name}-${name}.png`), fullPage: true });
    let page;
    try {
      page = context.pages()[0] || (await context.newPage());
      page.on("console", (m) => {
        if (m.type() === "error" && !BENIGN_CONSOLE_ERRORS.some((re) => re.test(m.text()))) consoleErrors.push(m.text());
        if (process.env.SMIRK_E2E_VERBOSE) t.diagnostic(`console.${m.type()}: ${m.text()}`);
      });
      page.on("pageerror", (e) => consoleErrors.push(`page error: ${e.message}`));
      page.on("requestfailed", (r) => consoleErrors.push(`request failed: ${r.url()} ${r.failure()?.errorText}`));
      page.on("request", (r) => {
        const u = new URL(r.url());
        if (u.protocol === "http:") requested.push(u.pathname);
        if (!["127.0.0.1", "localhost"].includes(u.hostname) && !["data:", "blob:"].includes(u.protocol)) {
          consoleErrors.push(`request off this machine: ${r.url()}`);
        }
      });

      // 1. the default bundle loads, with the random-weights warning
      await page.goto(BASE + mode.query);
      await waitState(page, ["ready"]);
      const backend = await page.evaluate(() => document.body.dataset.backend);
      const gpuAvailable = await page.evaluate(async () => !!(navigator.gpu && (await navigator.gpu.requestAdapter())));
      t.diagnostic(`backend: ${backend} (${await page.locator("#adapter").textContent()}); WebGPU adapter available: ${gpuAvailable}`);
      const note = await page.locator("#backend-note").textContent();
      t.diagnostic(`backend note: ${note}`);
      if (mode.name === "cpu") assert.equal(backend, "cpu");
      else if (gpuAvailable) {
        // The browser has an adapter: "webgpu" must use it, and "auto" too unless it is a
        // software fallback adapter.
        assert.equal(backend, "webgpu", `WebGPU adapter available but the page runs on ${backend} (${note})`);
        const auto = await page.evaluate(async () => {
          const a = await navigator.gpu.requestAdapter();
          const s = await window.smirkDemo.Smirk.load("models/default.bundle", { backend: "auto" });
          const out = { backend: s.backend, reason: s.fallbackReason, fallbackAdapter: !!(a.info?.isFallbackAdapter ?? a.isFallbackAdapter) };
          s.free();
          return out;
        });
        t.diagnostic(`"auto" with this adapter: ${JSON.stringify(auto)}`);
        assert.equal(auto.backend, auto.fallbackAdapter ? "cpu" : "webgpu");
      } else {
        t.diagnostic("this chromium gives no WebGPU adapter: the WebGPU run tests the CPU fallback only");
        assert.equal(backend, "cpu");
        assert.match(note, /WebGPU|adapter/);
        if (process.env.SMIRK_E2E_REQUIRE_WEBGPU === "1") assert.fail("SMIRK_E2E_REQUIRE_WEBGPU=1 but no adapter");
      }
      // The default is the open model (assets/smirk-open.bundle); with SMIRK_DEMO_BUNDLE=fixtures
      // it is made from the fixtures, and the page must say the weights are random.
      const weights = await page.locator("#weights-name").textContent();
      t.diagnostic(`default weights: ${weights}`);
      // The Weights line is short: a name, the licence and a link to the whole manifest (which
      // keeps the weights' full description).
      assert.ok(weights.length <= 120, `the Weights line is short (${weights.length} characters): ${weights}`);
      assert.ok((await page.locator("#weights-licence").textContent()).length > 0, "the Weights line names the licence");
      const manifest = await page.evaluate(async () => {
        const a = document.getElementById("weights-link");
        return a && a.href.startsWith("blob:") ? (await fetch(a.href)).json() : null;
      });
      assert.ok(manifest?.weights?.name?.startsWith(await page.locator("#weights-short").textContent().then((s) => s.replace(/…$/, ""))),
        "the Weights link opens the bundle's manifest, with the full weights name");
      const randomShown = await page.locator("#random-warning").isVisible();
      if (/RANDOM/.test(weights)) assert.ok(randomShown, "the page says the default weights are random");
      else {
        assert.match(weights, /open default/, "the default bundle is the project's open one");
        assert.match(await page.locator("#weights-licence").textContent(), /^non-commercial research use/, "the open default's licence, in short");
        assert.ok(!randomShown, "no random-weights warning on the open default");
      }
      const imageSize = await page.evaluate(() => window.smirkDemo.smirk?.imageSize ?? 224);
      assert.equal(await page.evaluate(() => window.smirkDemo.smirk.mirrorAverage), true, "mirror averaging is on, as its box");
      assert.equal(await page.evaluate(() => window.smirkDemo.smirk.views), 5, "five test-time views, as the menu");
      await shot("1-loaded");

      // 2. upload the photo; MediaPipe's FaceLandmarker (tasks-vision) finds the face
      await page.setInputFiles("#photo-input", IMAGE);
      const state = await waitState(page, ["reconstructed", "need-box"]);
      const face = await page.evaluate(() => document.body.dataset.face);
      t.diagnostic(`face from: ${face} (${await page.locator("#face-status").textContent()})`);
      if (state === "need-box") await shot("2-no-face");
      assert.equal(face, "landmarks", "FaceLandmarker finds the face in the demo photo");
      for (const p of ["/vendor/tasks-vision/vision_bundle.mjs", "/vendor/face_landmarker/face_landmarker.task"]) {
        assert.ok(requested.includes(p), `the page loads ${p}`);
      }
      assert.ok(requested.some((p) => /^\/vendor\/tasks-vision\/wasm\/vision_wasm_(nosimd_)?internal\.wasm$/.test(p)), "the page loads tasks-vision's wasm");
      const mp = await page.evaluate(() => {
        const f = window.smirkDemo.mpFace, c = document.getElementById("photo");
        const pts = Array.from(f.landmarks);
        const inside = pts.every((v, i) => v >= 0 && v <= (i % 2 ? c.height : c.width));
        return { n: pts.length / 2, inside, blendshapes: f.blendshapes, headPose: f.headPose };
      });
      t.diagnostic(`MediaPipe: head pose ${JSON.stringify(mp.headPose)}; jawOpen ${mp.blendshapes.jawOpen?.toFixed(3)}, eyeBlinkLeft ${mp.blendshapes.eyeBlinkLeft?.toFixed(3)}, eyeBlinkRight ${mp.blendshapes.eyeBlinkRight?.toFixed(3)}`);
      assert.equal(mp.n, 478);
      assert.ok(mp.inside, "the landmarks lie on the photo");
      for (const k of ["jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "mouthSmileLeft", "mouthSmileRight"]) {
        assert.ok(mp.blendshapes[k] >= 0 && mp.blendshapes[k] <= 1, `blendshape ${k}: ${mp.blendshapes[k]}`);
      }
      assert.equal(Object.keys(mp.blendshapes).length, 52, "52 blendshape scores");
      // test_image2.png looks at the camera: a small head turn
      assert.ok(["yaw", "pitch", "roll"].every((k) => Math.abs(mp.headPose[k]) < 25), JSON.stringify(mp.headPose));
      // The readout beside SMIRK's reading: both columns filled
      assert.ok(await page.locator("#face-readout").isVisible(), "the blendshape / head-pose readout is shown");
      const readout = await page.locator("#face-readout tbody tr").evaluateAll((rows) => rows.map((r) => [...r.cells].map((c) => c.textContent)));
      t.diagnostic(`readout: ${JSON.stringify(readout)}`);
      const cell = (label) => readout.find((r) => r[0].startsWith(label));
      const POSE = /^-?\d+ \/ -?\d+ \/ -?\d+°$/;
      assert.match(cell("head")[1], POSE);
      assert.match(cell("head")[2], POSE);
      assert.equal(cell("jaw open")[1], mp.blendshapes.jawOpen.toFixed(2));
      assert.match(cell("jaw open")[2], /^-?\d+\.\d\d rad$/);
      assert.match(cell("eye closed")[1], /^\d\.\d\d \/ \d\.\d\d$/);
      assert.match(cell("eye closed")[2], /^-?\d\.\d\d \/ -?\d\.\d\d$/);
      assert.match(cell("smile")[1], /^\d\.\d\d \/ \d\.\d\d$/);
      // The open default carries an ARKit map and a translator: its scores and the confidence.
      assert.match(cell("smile")[2], /^\d\.\d\d \/ \d\.\d\d$/);
      assert.match(cell("jawOpen")[2], /^\d\.\d\d$/);
      assert.match(cell("confidence")[2], /^\d\.\d\d$/);
      const fit = await page.evaluate(() => window.smirkDemo.rec.fit);
      t.diagnostic(`fit: ${JSON.stringify(fit)}`);
      assert.ok(fit && fit.steps >= 1, "the demo fits the face model to MediaPipe's landmarks");
      for (const id of ["render", "masked", "synth"]) {
        const s = await canvasSummary(page, id);
        assert.equal(s.width, imageSize, `${id} is ${imageSize} wide (the bundle's image size)`);
        assert.ok(s.spread > 0, `${id} is not blank`);
      }
      const photo = await canvasSummary(page, "photo");
      assert.deepEqual([photo.width, photo.height], [256, 256]);
      const timings = await page.locator("#timings-table tbody tr").count();
      assert.ok(timings >= 3, "per-stage timings are shown");
      await shot("3-reconstructed");

      // 3. move the jaw slider: a new re-render comes back
      const before = await canvasSummary(page, "synth");
      const photoBefore = await canvasSummary(page, "photo");
      const version = Number(await page.locator("#synth").getAttribute("data-version"));
      const slider = page.locator("#slider-jaw-0");
      const sb = await slider.boundingBox();
      await page.mouse.click(sb.x + sb.width * 0.9, sb.y + sb.height / 2);
      const jaw = Number(await slider.inputValue());
      t.diagnostic(`jaw slider → ${jaw}`);
      await page.waitForFunction((v) => Number(document.getElementById("synth").dataset.version) > v && document.body.dataset.state === "reconstructed", version, { timeout: TIMEOUT, polling: 250 });
      await waitState(page, ["reconstructed"]);
      const after = await canvasSummary(page, "synth");
      assert.notEqual(after.hash, before.hash, "the re-render changed with the jaw");
      // The photo shows the edit: the edited photo, with the edited mesh's render on it.
      const edited = await page.evaluate(() => {
        const e = window.smirkDemo.lastEdit;
        return e && { photo: !!e.photo, vertices: e.vertices.length, same: e.vertices === window.smirkDemo.rec.vertices };
      });
      assert.ok(edited && edited.photo && edited.vertices > 0 && !edited.same, JSON.stringify(edited));
      assert.notEqual((await canvasSummary(page, "photo")).hash, photoBefore.hash, "the photo follows the edit");
      t.diagnostic(`timings (${backend}): ${await page.evaluate(() => JSON.stringify(window.smirkDemo.timings))}`);

      // 4. turn the 3D view, download the OBJ
      await page.locator("#mesh3d").scrollIntoViewIfNeeded(); // page.mouse does not scroll
      const mb = await page.locator("#mesh3d").boundingBox();
      const mesh0 = await canvasSummary(page, "mesh3d");
      await page.mouse.move(mb.x + mb.width / 2, mb.y + mb.height / 2);
      await page.mouse.down();
      await page.mouse.move(mb.x + mb.width * 0.8, mb.y + mb.height * 0.45, { steps: 6 });
      await page.mouse.up();
      await page.waitForTimeout(200);
      assert.notEqual((await canvasSummary(page, "mesh3d")).hash, mesh0.hash, "the 3D view turned");
      const [download] = await Promise.all([page.waitForEvent("download"), page.click("#dl-obj")]);
      const obj = fs.readFileSync(await download.path(), "utf8");
      assert.match(obj, /^v /m, "the OBJ has vertices");
      assert.match(obj, /^f /m, "the OBJ has faces");
      const [glbDownload] = await Promise.all([page.waitForEvent("download"), page.click("#dl-glb")]);
      const glb = fs.readFileSync(await glbDownload.path());
      assert.equal(glb.subarray(0, 4).toString("latin1"), "glTF", "the glTF download is a .glb");
      assert.equal(glb.readUInt32LE(8), glb.length, "the .glb header gives its length");
      await shot("4-edited");

      // 5. reset brings back the reconstruction's own re-render
      await page.click("#reset");
      assert.equal((await canvasSummary(page, "synth")).hash, before.hash, "reset restores the re-render");

      // 5a. on WebGPU: the GPU rasterizer in the browser against the CPU one, for the same
      //     parameters, with render_ref.md's tolerances (coverage over the union, interior)
      if (backend === "webgpu") {
        const cmp = await page.evaluate(async () => {
          const demo = window.smirkDemo;
          const cpu = await demo.Smirk.load("models/default.bundle", { backend: "cpu" });
          try {
            const [g, c] = [await demo.smirk.render(demo.rec.params), await cpu.render(demo.rec.params)];
            let union = 0, agree = 0, both = 0, close = 0;
            for (let k = 0; k < g.data.length; k += 4) {
              const a = g.data[k] > 0, b = c.data[k] > 0;
              if (a || b) { union++; if (a === b) agree++; }
              if (a && b) { both++; if (Math.abs(g.data[k] - c.data[k]) <= 1) close++; }
            }
            return { union, coverage: agree / union, interior: close / both };
          } finally {
            cpu.free();
          }
        });
        t.diagnostic(`GPU vs CPU rasterizer in the page: ${JSON.stringify(cmp)}`);
        assert.ok(cmp.union > 1000 && cmp.coverage >= 0.995 && cmp.interior >= 0.995, JSON.stringify(cmp));
      }

      // 5b. on WebGPU: the device is lost (destroyed, as a GPU reset would); the next edit falls
      //     back to the CPU, the page says so, and the re-render still comes back
      if (backend === "webgpu") {
        const lost = await page.evaluate(() => window.smirkDemo.Smirk.loseWebGpuDeviceForTesting());
        assert.equal(lost, true);
        const v = Number(await page.locator("#synth").getAttribute("data-version"));
        await slider.scrollIntoViewIfNeeded();
        const sb2 = await slider.boundingBox();
        await page.mouse.click(sb2.x + sb2.width * 0.7, sb2.y + sb2.height / 2);
        await page.waitForFunction((v) => Number(document.getElementById("synth").dataset.version) > v && document.body.dataset.state === "reconstructed", v, { timeout: TIMEOUT, polling: 250 });
        await waitState(page, ["reconstructed"]);
        const after = await page.evaluate(() => ({ backend: document.body.dataset.backend, fallback: document.body.dataset.fallback }));
        t.diagnostic(`after losing the device: ${JSON.stringify(after)}`);
        assert.equal(after.backend, "cpu");
        assert.match(after.fallback, /WebGPU failed mid-run/);
        assert.ok((await canvasSummary(page, "synth")).spread > 0);
        await shot("5-device-lost");
      }

      // 6. the box fallback (once, on the CPU run: it is slow)
      if (mode.name === "cpu") {
        await page.click("#box-draw");
        await dragFaceBox(page);
        await page.waitForFunction(() => document.body.dataset.face === "box" && document.body.dataset.state === "reconstructed", null, { timeout: TIMEOUT, polling: 250 });
        await waitState(page, ["reconstructed"]);
        assert.ok((await canvasSummary(page, "synth")).spread > 0);
        await shot("5-box");
      }

      // 7. your own weights: the fixtures' FLAME, assets and checkpoint through Smirk.convert in
      //    the page, then the photo is reconstructed again with the new bundle (CPU run only)
      if (mode.name === "cpu") {
        const assets = ["l_eyelid.npy", "r_eyelid.npy", "landmark_embedding.npy", "mediapipe_landmark_embedding.npz", "FLAME_masks.pkl", "FLAME_masks_triangles.npy"];
        await page.setInputFiles("#own-many", [
          path.join(shared, "reference/flame_synthetic_py2.pkl"),
          path.join(shared, "reference/smirk_random.pt"),
          ...assets.map((a) => path.join(shared, "assets/smirk", a)),
        ]);
        assert.match(await page.locator("#own-status").textContent(), /All eight files chosen/);
        const reconstructions = await page.evaluate(() => window.smirkDemo.reconstructions);
        await page.click("#own-convert");
        await page.waitForFunction(
          (n) => document.body.dataset.errors || (window.smirkDemo.reconstructions > n && document.body.dataset.state === "reconstructed" && /Your bundle is loaded/.test(document.getElementById("own-status").textContent)),
          reconstructions, { timeout: TIMEOUT, polling: 250 },
        );
        await waitState(page, ["reconstructed"]);
        const status = await page.locator("#own-status").textContent();
        t.diagnostic(`own weights: ${status}`);
        assert.match(status, /Your bundle is loaded/);
        assert.ok(await page.locator("#own-save").isEnabled());
        await shot("6-own-weights");
      }

      assert.deepEqual(consoleErrors, [], "no console errors");
      assert.deepEqual(await page.locator("#errors p").allTextContents(), []);

      // 8. FaceLandmarker cannot start (its model is missing): the page says so and asks for a
      //    face box (CPU run only; a page of its own, so nothing of the above is loaded)
      if (mode.name === "cpu") {
        const broken = await context.newPage();
        try {
          await broken.route("**/vendor/face_landmarker/face_landmarker.task", (r) => r.fulfill({ status: 404, body: "gone" }));
          await broken.goto(BASE + mode.query);
          await waitState(broken, ["ready"]);
          await broken.setInputFiles("#photo-input", IMAGE);
          await broken.waitForFunction(() => document.body.dataset.state === "need-box", null, { timeout: TIMEOUT, polling: 250 });
          const errors = await broken.locator("#errors p").allTextContents();
          const status = await broken.locator("#face-status").textContent();
          t.diagnostic(`without face_landmarker.task: ${errors.join(" | ")} / ${status}`);
          assert.ok(errors.some((e) => /FaceLandmarker/.test(e) && /face_landmarker\.task: HTTP 404/.test(e)), errors.join(" | "));
          assert.match(status, /could not run.*box/);
          assert.ok(await broken.locator("#photo.boxing").count(), "the photo waits for a face box");
          assert.ok(!(await broken.locator("#face-readout").isVisible()), "no MediaPipe readout without MediaPipe");
          await broken.screenshot({ path: path.join(ARTIFACTS, `${mode.name}-7-no-landmarker.png`), fullPage: true });
        } finally {
          await broken.close();
        }
      }
    } catch (e) {
      if (page) await shot("failure").catch(() => {});
      throw e;
    } finally {
      await context.close();
      fs.rmSync(profile, { recursive: true, force: true });
    }
  });
}
