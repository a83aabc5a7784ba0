// Builds the map viewer into dist/ (or the folder given as the first argument):
// CesiumJS's prebuilt Build/Cesium (Cesium.js, Workers, Assets, ThirdParty, Widgets) under
// cesium/, the page (src/) beside it, and a .br and a .gz sibling of every text file of
// 1 KiB or more, which the server sends to clients that accept them. Written to a temporary
// folder and renamed, so a server never sees half a build.
import { cpSync, existsSync, mkdirSync, readFileSync, readdirSync, renameSync, rmSync, statSync, writeFileSync } from "node:fs";
import { dirname, extname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import zlib from "node:zlib";

const here = dirname(fileURLToPath(import.meta.url));
const out = resolve(process.argv[2] ?? join(here, "dist"));
const tmp = `${out}.tmp-${process.pid}`;
const cesium = join(here, "node_modules", "cesium", "Build", "Cesium");
if (!existsSync(join(cesium, "Cesium.js"))) {
  console.error(`${cesium}/Cesium.js missing: run \`npm ci\` in ${here} first`);
  process.exit(1);
}
const version = JSON.parse(readFileSync(join(here, "node_modules", "cesium", "package.json"), "utf8")).version;

rmSync(tmp, { recursive: true, force: true });
mkdirSync(join(tmp, "cesium"), { recursive: true });
for (const part of ["Cesium.js", "Workers", "Assets", "ThirdParty", "Widgets"]) {
  cpSync(join(cesium, part), join(tmp, "cesium", part), { recursive: true });
}
cpSync(join(here, "src"), tmp, { recursive: true });
writeFileSync(join(tmp, "build.json"), JSON.stringify({ cesium: version }) + "\n");

const TEXT = new Set([".js", ".mjs", ".css", ".html", ".json", ".svg", ".xml", ".txt", ".wasm", ".glsl"]);
let files = 0, raw = 0, br = 0;
function compress(dir) {
  for (const name of readdirSync(dir)) {
    const p = join(dir, name);
    const st = statSync(p);
    if (st.isDirectory()) {
      compress(p);
    } else if (TEXT.has(extname(name)) && st.size >= 1024) {
      const data = readFileSync(p);
      const b = zlib.brotliCompressSync(data, {
        params: { [zlib.constants.BROTLI_PARAM_QUALITY]: 9, [zlib.constants.BROTLI_PARAM_SIZE_HINT]: data.length },
      });
      writeFileSync(`${p}.br`, b);
      writeFileSync(`${p}.gz`, zlib.gzipSync(data, { level: 9 }));
      files += 1;
      raw += data.length;
      br += b.length;
    }
  }
}
compress(tmp);
rmSync(out, { recursive: true, force: true });
renameSync(tmp, out);
console.log(`viewer built in ${out}: CesiumJS ${version}, ${files} files precompressed (${(raw / 1e6).toFixed(1)} MB -> ${(br / 1e6).toFixed(1)} MB br)`);
