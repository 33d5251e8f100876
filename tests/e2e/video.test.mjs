// End-to-end test of the demo page's Video panel (www/video.js) in Debian's chromium, driven by
// playwright-core, on the CPU backend. The clip is made at test time with ffmpeg from
// ../shared/assets/smirk/samples/dafoe.mp4 (its first 1.5 s, 640 wide, VP9 in WebM, which any
// chromium decodes; whether this one also decodes H.264 is reported) into a temp folder, never
// the repository. It is tracked (MediaPipe FaceLandmarker in video mode, then smirk.track), with
// no error shown or logged; the JSON download has one object per tracked frame and the CSV the
// documented header; Stop ends a second run early. Expects the page served at SMIRK_E2E_URL (scripts/test-e2e.sh); the
// screenshot goes to tests/e2e/artifacts/video.png.

import { test } from "node:test";
import assert from "node:assert/strict";
import { execFileSync } from "node:child_process";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, "../..");
const shared = process.env.SMIRK_SHARED || path.resolve(repo, "../shared");
const BASE = process.env.SMIRK_E2E_URL || "http://127.0.0.1:8080/";
const SOURCE = path.join(shared, "assets/smirk/samples/dafoe.mp4");
const ARTIFACTS = path.join(here, "artifacts");
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const TIMEOUT = Number(process.env.SMIRK_E2E_TIMEOUT_MS || 240000);
const SECONDS = 1.5;

/** TFLite's INFO line, which emscripten sends to console.error (as in demo.test.mjs). */
const BENIGN_CONSOLE_ERRORS = [/^INFO: Created TensorFlow Lite XNNPACK delegate for CPU\.$/];

fs.mkdirSync(ARTIFACTS, { recursive: true });

test("demo page: a video is tracked, shown with its overlay, and downloads as JSON and CSV", { timeout: 4 * TIMEOUT }, async (t) => {
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), "smirk-e2e-video-"));
  const clip = path.join(tmp, "dafoe-1.5s.webm");
  execFileSync("ffmpeg", ["-v", "error", "-y", "-t", String(SECONDS), "-i", SOURCE, "-an", "-vf", "scale=640:-2",
    "-c:v", "libvpx-vp9", "-b:v", "1M", "-deadline", "realtime", "-cpu-used", "8", clip]);
  const context = await chromium.launchPersistentContext(path.join(tmp, "profile"), {
    executablePath: CHROMIUM,
    headless: true,
    args: ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--disable-gpu", "--autoplay-policy=no-user-gesture-required"],
    viewport: { width: 1280, height: 1400 },
    acceptDownloads: true,
  });
  const consoleErrors = [];
  let page;
  try {
    page = context.pages()[0] || (await context.newPage());
    page.on("console", (m) => {
      if (m.type() === "error" && !BENIGN_CONSOLE_ERRORS.some((re) => re.test(m.text()))) consoleErrors.push(m.text());
    });
    page.on("pageerror", (e) => consoleErrors.push(`page error: ${e.message}`));
    page.on("request", (r) => {
      const u = new URL(r.url());
      if (!["127.0.0.1", "localhost"].includes(u.hostname) && !["data:", "blob:"].includes(u.protocol)) consoleErrors.push(`request off this machine: ${r.url()}`);
    });
    await page.goto(BASE + "?backend=cpu");
    await page.waitForFunction(() => document.body.dataset.state === "ready" || document.body.dataset.errors, null, { timeout: TIMEOUT, polling: 250 });
    const codecs = await page.evaluate(() => {
      const v = document.createElement("video");
      return { vp9: v.canPlayType('video/webm; codecs="vp9"'), h264: v.canPlayType('video/mp4; codecs="avc1.42E01E"') };
    });
    t.diagnostic(`chromium decodes: VP9/WebM "${codecs.vp9}", H.264/MP4 "${codecs.h264}"`);
    assert.ok(codecs.vp9, "chromium decodes VP9 in WebM");

    await page.setInputFiles("#video-input", clip);
    await page.waitForFunction(() => !document.getElementById("video-track").disabled || document.body.dataset.errors, null, { timeout: TIMEOUT, polling: 250 });
    t.diagnostic(await page.locator("#video-status").textContent());
    await page.click("#video-track");
    await page.waitForFunction(() => document.body.dataset.video === "tracked" || document.body.dataset.errors, null, { timeout: 3 * TIMEOUT, polling: 500 });
    const errors = await page.locator("#errors p").allTextContents();
    assert.deepEqual(errors, [], `the page shows errors: ${errors.join(" | ")}`);
    const status = await page.locator("#video-status").textContent();
    t.diagnostic(status);
    const summary = await page.evaluate(() => {
      const f = window.smirkDemo.video.frames;
      return {
        n: f.length,
        found: f.filter((x) => x.found).length,
        detected: window.smirkDemo.video.detected,
        increasing: f.every((x, i) => i === 0 || x.time > f[i - 1].time),
        frames: f.map((x) => x.frame),
        last: f.at(-1)?.time,
        confidence: f.map((x) => x.confidence ?? null),
        landmarksInside: f.every((x) => Array.from(x.landmarks).every((v, i) => v > -50 && v < (i % 2 ? 410 : 690))),
      };
    });
    t.diagnostic(`frames ${summary.n}, found ${summary.found}, MediaPipe landmarks on ${summary.detected}, last at ${summary.last?.toFixed(3)} s, confidence ${JSON.stringify(summary.confidence.slice(0, 5))}…`);
    // 45 frames at 29.97 fps; a play/pause step may let one slip by now and then.
    assert.ok(summary.n >= 30 && summary.n <= 46, `${summary.n} frames tracked`);
    assert.ok(summary.increasing, "frame times increase");
    assert.deepEqual(summary.frames, summary.frames.map((_, i) => i), "frames are numbered from 0");
    assert.ok(summary.found >= summary.n - 2, `the face was found on ${summary.found} of ${summary.n}`);
    assert.ok(summary.detected >= summary.n / 2, `MediaPipe found the face on ${summary.detected} frames`);
    assert.ok(summary.landmarksInside, "the tracked landmarks lie on the frame");

    // Downloads: JSON with one object per frame, CSV with the header and one row per frame.
    const [json] = await Promise.all([page.waitForEvent("download"), page.click("#video-dl-json")]);
    const frames = JSON.parse(fs.readFileSync(await json.path(), "utf8"));
    assert.ok(Array.isArray(frames) && frames.length === summary.n, `JSON: ${frames.length} objects for ${summary.n} frames`);
    for (const f of frames) {
      assert.equal(typeof f.time, "number");
      assert.equal(typeof f.found, "boolean");
      for (const k of ["expression", "jaw", "eyelid", "pose", "cam", "shape"]) assert.ok(Array.isArray(f.params[k]) && Array.isArray(f.rawParams[k]), k);
    }
    const [csv] = await Promise.all([page.waitForEvent("download"), page.click("#video-dl-csv")]);
    const lines = fs.readFileSync(await csv.path(), "utf8").trim().split("\n");
    const head = lines[0].split(",");
    const n = frames[0].params;
    const want = ["frame", "time", "found",
      ...["expression", "jaw", "eyelid", "pose", "cam"].flatMap((k) => n[k].map((_, i) => `${k}.${i}`))];
    assert.deepEqual(head, want, "the CSV header");
    assert.equal(lines.length, summary.n + 1);
    assert.ok(lines.slice(1).every((l) => l.split(",").length === want.length), "every CSV row has every column");
    const [glbDownload] = await Promise.all([page.waitForEvent("download"), page.click("#video-dl-glb")]);
    const glb = fs.readFileSync(await glbDownload.path());
    assert.equal(glb.subarray(0, 4).toString("latin1"), "glTF", "the animation download is a .glb");
    const gltfJson = JSON.parse(glb.subarray(20, 20 + glb.readUInt32LE(12)).toString("utf8"));
    assert.equal(gltfJson.animations?.length, 1, "one animation");

    // Playback with the overlay in step: it draws the frames it plays.
    const drawn = await page.evaluate(async () => {
      const o = document.getElementById("video-overlay");
      const seen = new Set();
      const video = document.getElementById("video");
      const watch = new MutationObserver(() => seen.add(o.dataset.frame));
      watch.observe(o, { attributes: true, attributeFilter: ["data-frame"] });
      document.getElementById("video-play").click();
      await new Promise((r) => { video.addEventListener("ended", r, { once: true }); setTimeout(r, 8000); });
      watch.disconnect();
      return seen.size;
    });
    t.diagnostic(`playback drew the overlay of ${drawn} distinct frames`);
    assert.ok(drawn >= 5, `playback drew the overlay of ${drawn} frames`);
    await page.evaluate(async () => {
      const video = document.getElementById("video");
      video.pause();
      video.currentTime = 0.7;
      await new Promise((r) => video.addEventListener("seeked", r, { once: true }));
    });
    await page.locator("section.video").screenshot({ path: path.join(ARTIFACTS, "video.png") });

    // Stop: tracking again, stopped after a few frames, ends cleanly with what it had.
    await page.click("#video-track");
    await page.waitForFunction(() => window.smirkDemo.video.frames.length >= 3 || document.body.dataset.errors, null, { timeout: TIMEOUT, polling: 100 });
    await page.click("#video-stop");
    await page.waitForFunction(() => document.body.dataset.video === "tracked" || document.body.dataset.errors, null, { timeout: TIMEOUT, polling: 250 });
    const stopped = await page.evaluate(() => ({ n: window.smirkDemo.video.frames.length, status: document.getElementById("video-status").textContent }));
    t.diagnostic(`after Stop: ${stopped.status}`);
    assert.ok(stopped.n >= 3 && stopped.n < summary.n, `${stopped.n} frames after Stop`);
    assert.match(stopped.status, /^Stopped/);
    assert.deepEqual(await page.locator("#errors p").allTextContents(), []);
    assert.deepEqual(consoleErrors, [], `console errors: ${consoleErrors.join(" | ")}`);
  } catch (e) {
    if (page) await page.screenshot({ path: path.join(ARTIFACTS, "video-failure.png"), fullPage: true }).catch(() => {});
    throw e;
  } finally {
    await context.close();
    fs.rmSync(tmp, { recursive: true, force: true });
  }
});
