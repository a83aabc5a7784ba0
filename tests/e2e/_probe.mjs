import puppeteer from "puppeteer-core";
const url = process.argv[2];
const extra = (process.argv[3] ?? "").split(" ").filter(Boolean);
const t0 = Date.now();
const since = () => ((Date.now() - t0) / 1000).toFixed(1);
const browser = await puppeteer.launch({
  protocolTimeout: 900_000, executablePath: "/usr/bin/chromium", headless: true,
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1024,640", ...extra],
});
const page = await browser.newPage();
await page.setViewport({ width: 1024, height: 640, deviceScaleFactor: 1 });
const reqs = {};
page.on("request", (req) => { const m = req.url().match(/\/(ortho|heights|trees|content|subtrees|datasets|tileset)/); const k = m ? m[1] : "other"; reqs[k] = (reqs[k] ?? 0) + 1; });
await page.evaluateOnNewDocument(() => {
  window.__frames = []; 
  const hook = () => { if (window.treeon?.viewer) { const s = window.treeon.viewer.scene; s.preRender.addEventListener(() => { window.__pre = performance.now(); }); s.postRender.addEventListener(() => { window.__frames.push([performance.now(), performance.now() - window.__pre]); }); } else setTimeout(hook, 20); };
  hook();
});
await page.goto(url, { waitUntil: "load", timeout: 120_000 });
console.log(since(), "loaded");
let last = 0;
while (true) {
  const st = await page.evaluate(() => ({ ready: window.treeonReady, err: window.treeonErrors, n: window.__frames.length,
    ms: window.__frames.slice(-5).map(f => Math.round(f[1])), g: window.treeon?.viewer.scene.globe.tilesLoaded, t: window.treeon?.tileset.tilesLoaded }));
  console.log(since(), JSON.stringify(st), JSON.stringify(reqs));
  if (st.ready || st.err.length) break;
  await new Promise(r => setTimeout(r, 3000));
}
const fr = await page.evaluate(() => window.__frames.map(f => Math.round(f[1])));
console.log("frames", fr.length, "sum ms", fr.reduce((a,b)=>a+b,0), "max", Math.max(...fr));
await browser.close();
