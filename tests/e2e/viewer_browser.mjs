// Drives Debian's Chromium (headless, WebGL through SwiftShader) on treeon's map viewer with
// puppeteer-core, for tests/e2e/test_viewer.py.
//
//   node viewer_browser.mjs URL OUT_DIR APEXES_JSON
//
// Loads URL (the page at /), waits for window.treeonReady, then takes screenshots of the
// same view: trees.png (the 3D trees on the DTM), picked.png (after a click on a tree),
// bare.png (the same without the trees) and surface.png (the 2.5D DSM toggle). It projects the tree apexes (APEXES_JSON: a list of
// {id, lon, lat, h}) to window pixels, clicks on trees until one pick shows its properties
// in the panel, and prints one JSON object: console errors, page errors, failed requests,
// requests to anything but URL's origin (refused: the page must work offline), timings,
// the projected apexes and the picked tree.
import { readFileSync } from "node:fs";
import { join } from "node:path";
import puppeteer from "puppeteer-core";

const [url, outDir, apexFile] = process.argv.slice(2);
const apexes = JSON.parse(readFileSync(apexFile, "utf8"));
const origin = new URL(url).origin;
const WIDTH = 1024;
const HEIGHT = 640;
const t0 = Date.now(); // TREEON_READY_TIMEOUT_S: how long to wait for each view (default 300 s)
const since = () => (Date.now() - t0) / 1000;

const result = { console_errors: [], page_errors: [], failed_requests: [], offline_violations: [], timings: {}, max_zoom: {} };
const browser = await puppeteer.launch({
  // Heavy point content keeps SwiftShader's main thread busy for minutes: allow calls that long.
  protocolTimeout: 900_000,
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  headless: true,
  args: [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--no-first-run",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    `--window-size=${WIDTH},${HEIGHT}`,
  ],
});
try {
  const page = await browser.newPage();
  await page.setViewport({ width: WIDTH, height: HEIGHT, deviceScaleFactor: 1 });
  await page.setRequestInterception(true);
  page.on("request", (req) => {
    const u = req.url();
    if (u.startsWith("data:") || u.startsWith("blob:") || u.startsWith(origin + "/")) {
      // The deepest raster tiles asked for, per route.
      // The implicit tileset's content is the tree tiles (content/{z}/…: the trees' zoom).
      const m = u.match(/\/(ortho|heights|trees|content)\/(\d+)\//);
      const family = m && (m[1] === "content" ? "trees" : m[1]);
      if (m) result.max_zoom[family] = Math.max(result.max_zoom[family] ?? 0, Number(m[2]));
      if (/\/subtrees\//.test(u)) result.subtrees = (result.subtrees ?? 0) + 1;
      req.continue();
    } else {
      result.offline_violations.push(u);
      req.abort();
    }
  });
  page.on("console", (msg) => {
    if (msg.type() === "error") result.console_errors.push(msg.text());
  });
  page.on("pageerror", (e) => result.page_errors.push(String(e)));
  page.on("requestfailed", (req) => result.failed_requests.push(`${req.url()}: ${req.failure()?.errorText}`));
  page.on("response", (resp) => {
    if (resp.status() >= 400) result.failed_requests.push(`${resp.url()}: HTTP ${resp.status()}`);
  });

  await page.goto(url, { waitUntil: "load", timeout: 120_000 });
  const ready = async (what) => {
    await page.waitForFunction(() => window.treeonReady === true || window.treeonErrors.length > 0, {
      timeout: Number(process.env.TREEON_READY_TIMEOUT_S ?? 300) * 1000,
      polling: 250,
    });
    result.timings[what] = since();
  };
  await ready("trees_ready_s");
  result.errors_in_page = await page.evaluate(() => window.treeonErrors);
  result.model_text = await page.evaluate(() => document.getElementById("model").textContent);
  await page.screenshot({ path: join(outDir, "trees.png") });

  result.projected = await page.evaluate(
    (list) => list.map((a) => ({ ...a, ...(window.treeon.project(a.lon, a.lat, a.h) ?? { x: null, y: null }) })),
    apexes,
  );
  result.camera_height_m = await page.evaluate(() => window.treeon.viewer.camera.positionCartographic.height);

  // Click just below apexes (inside the crown) until a pick opens the panel.
  const inView = result.projected.filter((a) => a.x > 20 && a.x < WIDTH - 20 && a.y > 20 && a.y < HEIGHT - 20 && a.x > 290);
  result.pick = null;
  const t1 = Date.now();
  result.pick_tries = 0;
  for (const a of inView.slice(0, 12)) {
    for (const dy of [4, 8]) {
      result.pick_tries += 1;
      await page.mouse.click(a.x, a.y + dy);
      await new Promise((r) => setTimeout(r, 100));
      const shown = await page.evaluate(() => {
        const t = document.getElementById("tree");
        if (t.hidden) return null;
        const v = (id) => document.getElementById(id).textContent;
        return { id: v("tree-id"), height: v("tree-height"), crown: v("tree-crown"), isolated: v("tree-isolated"), confidence: v("tree-confidence") };
      });
      if (shown) {
        result.pick = { clicked: { id: a.id, x: a.x, y: a.y + dy }, panel: shown };
        // The picked tree highlighted, its properties in the panel.
        await page.evaluate(() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r))));
        await page.screenshot({ path: join(outDir, "picked.png") });
        break;
      }
    }
    if (result.pick) break;
  }
  result.timings.pick_s = (Date.now() - t1) / 1000;
  // Unselect (so the highlight is not in the comparison shots).
  await page.evaluate(() => window.treeon.pickAt(-1, -1));

  await page.evaluate(() => window.treeon.showTrees(false));
  await ready("bare_ready_s");
  await page.screenshot({ path: join(outDir, "bare.png") });
  await page.evaluate(() => window.treeon.showTrees(true));

  await page.click('button[data-mode="surface"]');
  await page.waitForFunction(() => window.treeon.mode === "surface");
  await ready("surface_ready_s");
  result.mode_after_toggle = await page.evaluate(() => window.treeon.mode);
  await page.screenshot({ path: join(outDir, "surface.png") });
  result.errors_in_page = await page.evaluate(() => window.treeonErrors);
} finally {
  await browser.close();
}
result.timings.total_s = since();
console.log(JSON.stringify(result));
