// End-to-end test of the glTF viewer (www/gltf.html) in Debian's chromium, driven by
// playwright-core: it loads a .glb (SMIRK_E2E_GLB, default out/gltf/animated.glb, which
// scripts/test-gltf.sh writes) through the file input, then through ?src=, with no console
// error, lists a slider per morph target, and plays the animation. Expects www/ served at
// SMIRK_E2E_URL (scripts/test-e2e.sh) with three.js vendored (scripts/build-www.sh).

import { test } from "node:test";
import assert from "node:assert/strict";
import fs from "node:fs";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, "../..");
const BASE = process.env.SMIRK_E2E_URL || "http://127.0.0.1:8080/";
const GLB = path.resolve(repo, process.env.SMIRK_E2E_GLB || "out/gltf/animated.glb");
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const ARTIFACTS = path.join(here, "artifacts");

test("the glTF viewer loads a .glb with its morph targets and animation, no console error", async () => {
  assert.ok(fs.existsSync(GLB), `${GLB} is missing: run scripts/test-gltf.sh first`);
  const browser = await chromium.launch({
    executablePath: CHROMIUM,
    args: ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
  });
  try {
    const page = await browser.newPage({ viewport: { width: 1000, height: 700 } });
    const errors = [];
    page.on("console", (m) => m.type() === "error" && errors.push(m.text()));
    page.on("pageerror", (e) => errors.push(String(e)));
    // The same file served beside the page, for ?src=.
    await page.route("**/test.glb", (r) => r.fulfill({ body: fs.readFileSync(GLB), contentType: "model/gltf-binary" }));

    await page.goto(new URL("gltf.html", BASE).href);
    await page.locator("#file").setInputFiles(GLB);
    await page.waitForSelector("body[data-state=loaded], body[data-state=error]", { timeout: 60000 });
    assert.equal(await page.getAttribute("body", "data-state"), "loaded", await page.textContent("#errors"));
    const status = await page.textContent("#status");
    const targets = Number(/(\d+) morph targets/.exec(status)?.[1]);
    assert.ok(targets > 2, status);
    assert.match(status, /5 joints, animation of/);
    assert.equal(await page.locator("#targets input").count(), targets);
    await page.locator("#play").check();
    await page.waitForTimeout(300);
    fs.mkdirSync(ARTIFACTS, { recursive: true });
    await page.screenshot({ path: path.join(ARTIFACTS, "gltf-viewer.png") });

    await page.goto(new URL("gltf.html?src=test.glb", BASE).href);
    await page.waitForSelector("body[data-state=loaded], body[data-state=error]", { timeout: 60000 });
    assert.equal(await page.getAttribute("body", "data-state"), "loaded", await page.textContent("#errors"));
    assert.deepEqual(errors, []);
  } finally {
    await browser.close();
  }
});
