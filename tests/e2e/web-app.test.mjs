// End-to-end test of examples/web-app: the smirk-wasm tarball installed into a Vite app and built
// for production, opened in Debian's chromium (playwright-core) at SMIRK_WEB_APP_URL
// (scripts/test-package.sh builds and serves it). Uploads a photo; the app reconstructs it on
// the open default and edits it; the test checks what the app left in document.body.dataset and
// that its canvases hold pictures. A screenshot goes to tests/e2e/artifacts/web-app.png.

import { test } from "node:test";
import assert from "node:assert/strict";
import fs from "node:fs";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const here = path.dirname(fileURLToPath(import.meta.url));
const shared = process.env.SMIRK_SHARED || path.resolve(here, "../../../shared");
const URL_ = process.env.SMIRK_WEB_APP_URL || "http://127.0.0.1:8182/";
const IMAGE = path.join(shared, "assets/smirk/samples/test_image2.png");
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const TIMEOUT = Number(process.env.SMIRK_E2E_TIMEOUT_MS || 240000);

test("the Vite app built over the packed package reconstructs and edits a photo", async () => {
  const browser = await chromium.launch({ executablePath: CHROMIUM, args: ["--no-sandbox", "--disable-gpu", "--no-first-run"] });
  try {
    const page = await browser.newPage();
    const logs = [];
    page.on("console", (m) => logs.push(`${m.type()}: ${m.text()}`));
    page.on("pageerror", (e) => logs.push(`pageerror: ${e.message}`));
    const failed = [];
    page.on("requestfailed", (r) => failed.push(r.url()));
    await page.goto(URL_);
    const ready = await page
      .waitForFunction(() => document.body.dataset.ready || document.body.dataset.error, null, { timeout: TIMEOUT })
      .then((h) => h.jsonValue())
      .catch((e) => assert.fail(`the app never loaded the model: ${e.message}\n${logs.join("\n")}`));
    assert.equal(await page.evaluate(() => document.body.dataset.error ?? null), null, `load failed\n${logs.join("\n")}`);
    assert.equal(ready, "cpu");
    assert.match(await page.textContent("#model"), /open default.*non-commercial/);

    await page.setInputFiles("#photo", IMAGE);
    await page.waitForFunction(() => document.body.dataset.result || document.body.dataset.error, null, { timeout: TIMEOUT });
    const error = await page.evaluate(() => document.body.dataset.error ?? null);
    assert.equal(error, null, `the app failed: ${error}\n${logs.join("\n")}`);
    const result = JSON.parse(await page.evaluate(() => document.body.dataset.result));
    assert.deepEqual([result.width, result.height, result.editedWidth], [256, 256, 256]);
    assert.ok(Math.abs(result.jaw - 0.3) < 1e-6);
    assert.ok(result.expression.every(Number.isFinite));
    // Both canvases hold pictures, and the edit changed some pixels of the photo.
    const diff = await page.evaluate(() => {
      const read = (id) => { const c = document.getElementById(id); return c.getContext("2d").getImageData(0, 0, c.width, c.height).data; };
      const a = read("overlay"), b = read("edited");
      let changed = 0, spread = 0;
      for (let i = 0; i < a.length; i++) { if (a[i] !== b[i]) changed++; spread = Math.max(spread, b[i]); }
      return { changed, spread };
    });
    assert.ok(diff.changed > 0 && diff.spread > 0, JSON.stringify(diff));
    assert.deepEqual(failed, [], "requests that failed");
    fs.mkdirSync(path.join(here, "artifacts"), { recursive: true });
    await page.screenshot({ path: path.join(here, "artifacts/web-app.png"), fullPage: true });
  } finally {
    await browser.close();
  }
});
