// The treeon map viewer: CesiumJS on the dataset's own rasters and trees, all served by
// treeon (no Cesium ion, no default imagery, terrain or geocoder: it works offline).
//
// - Imagery: the orthophoto as XYZ tiles (ortho/{z}/{x}/{y}.png, warped to web mercator by
//   the server through GDAL), limited to the dataset's bounds.
// - Terrain: heightmaps of the same tiles (heights/{z}/{x}/{y}.f32): the DTM under the 3D
//   trees, or the DSM for the 2.5D view ("2.5D surface"), the orthophoto draped on it.
// - Trees: the dataset's tileset.json (3D Tiles 1.1 point clouds); a click picks a tree
//   (EXT_mesh_features feature id) and shows its EXT_structural_metadata properties.
//
// For scripts and tests: window.treeonReady (true once the view's terrain, imagery and
// tiles are loaded and drawn), window.treeonErrors (what went wrong), and window.treeon
// (the viewer, the tileset, setMode, showTrees, project, pickAt).

const Cesium = window.Cesium;
const params = new URLSearchParams(window.location.search);
const $ = (id) => document.getElementById(id);

window.treeonReady = false;
window.treeonErrors = [];

function report(what, error) {
  const message = `${what}: ${error?.message ?? error}`;
  window.treeonErrors.push(message);
  console.error(`treeon viewer: ${message}`);
  $("status").textContent = message;
}
window.addEventListener("error", (e) => report("script error", e.message));
window.addEventListener("unhandledrejection", (e) => report("unhandled rejection", e.reason));

// Never used: nothing here asks Cesium ion for anything.
Cesium.Ion.defaultAccessToken = "";

const HEIGHTMAP = 65;
const tiling = new Cesium.WebMercatorTilingScheme();

async function fetchOk(url, as) {
  const r = await fetch(url);
  if (!r.ok) {
    let detail = `${r.status}`;
    try {
      const body = await r.json();
      detail = `${r.status} ${body.error}: ${body.message}`;
    } catch {
      // not a JSON error
    }
    throw new Error(`${url}: ${detail}`);
  }
  return as === "json" ? r.json() : r.arrayBuffer();
}

/// A terrain provider over the server's heightmaps of `surface` (dsm or dtm). Outside the
/// dataset, and above it at zooms it does not serve, the ground is flat at `base` metres;
/// past the rasters' native zoom (deeper tiles hold no more detail) its heightmaps are
/// interpolated here instead of asked for.
function heightsTerrain(ds, base, rect, surface) {
  const n = HEIGHTMAP;
  const top = Math.min(ds.heights_native_zoom ?? ds.max_zoom, ds.max_zoom);
  const flat = new Float32Array(n * n).fill(base);
  // The heightmaps at the native zoom, which deeper tiles are interpolated from (the last 256).
  const cache = new Map();
  const url = (z, x, y) => `datasets/${encodeURIComponent(ds.name)}/heights/${z}/${x}/${y}.f32?surface=${surface}`;
  const fetchHeights = (z, x, y) =>
    fetchOk(url(z, x, y)).then((buf) => {
      const h = new Float32Array(buf);
      if (h.length !== n * n) throw new Error(`${url(z, x, y)}: ${h.length} heights, not ${n * n}`);
      return h.map((v) => (Number.isFinite(v) ? v : base));
    });
  const load = (z, x, y) => {
    const key = `${z}/${x}/${y}`;
    if (!cache.has(key)) {
      cache.set(key, fetchHeights(z, x, y));
      if (cache.size > 256) cache.delete(cache.keys().next().value);
    }
    return cache.get(key);
  };
  return new Cesium.CustomHeightmapTerrainProvider({
    width: n,
    height: n,
    tilingScheme: tiling,
    callback: (x, y, level) => {
      // A copy each time: Cesium keeps (and may hand to a worker) each tile's buffer.
      if (level < ds.min_zoom) return flat.slice();
      if (!Cesium.Rectangle.intersection(tiling.tileXYToRectangle(x, y, level), rect)) return flat.slice();
      const promise =
        level < top
          ? fetchHeights(level, x, y)
          : level === top
            ? load(level, x, y).then((h) => h.slice())
            : zoomIn(load, top, x, y, level, n);
      return promise.catch((e) => {
        report(`${surface} heights ${level}/${x}/${y}`, e);
        return flat.slice();
      });
    },
  });
}

/// The heightmap of a tile deeper than `maxZoom`, bilinear from its ancestor's.
async function zoomIn(load, maxZoom, x, y, level, n) {
  const d = level - maxZoom;
  const k = 2 ** d;
  const ax = Math.floor(x / k);
  const ay = Math.floor(y / k);
  const h = await load(maxZoom, ax, ay);
  const out = new Float32Array(n * n);
  const at = (c, r) => h[r * n + c];
  for (let r = 0; r < n; r++) {
    const v = ((y - ay * k) + r / (n - 1)) / k * (n - 1);
    const r0 = Math.min(Math.floor(v), n - 2);
    const tv = v - r0;
    for (let c = 0; c < n; c++) {
      const u = ((x - ax * k) + c / (n - 1)) / k * (n - 1);
      const c0 = Math.min(Math.floor(u), n - 2);
      const tu = u - c0;
      const top = at(c0, r0) * (1 - tu) + at(c0 + 1, r0) * tu;
      const bottom = at(c0, r0 + 1) * (1 - tu) + at(c0 + 1, r0 + 1) * tu;
      out[r * n + c] = top * (1 - tv) + bottom * tv;
    }
  }
  return out;
}

/// The surface under the trees (the DTM; the DSM for a dataset that has no DTM) and the
/// height the flat surroundings sit at: its median over the tile holding the dataset's
/// centre at the shallowest zoom.
async function baseHeight(ds, centre) {
  const ground = (ds.height_surfaces ?? ["dsm", "dtm"]).includes("dtm") ? "dtm" : "dsm";
  const z = ds.min_zoom;
  const xy = tiling.positionToTileXY(centre, z);
  const buf = await fetchOk(`datasets/${encodeURIComponent(ds.name)}/heights/${z}/${xy.x}/${xy.y}.f32?surface=${ground}`);
  const h = Array.from(new Float32Array(buf)).filter(Number.isFinite).sort((a, b) => a - b);
  return { base: h.length ? h[Math.floor(h.length / 2)] : 0, ground };
}

/// Whether WebGL draws on the CPU (SwiftShader, llvmpipe, lavapipe: a machine or VM without
/// a GPU). There every multisample is drawn in software, so the viewer turns MSAA off.
function softwareWebGl() {
  const canvas = document.createElement("canvas");
  const gl = canvas.getContext("webgl2") ?? canvas.getContext("webgl");
  if (!gl) return false;
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  const renderer = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
  gl.getExtension("WEBGL_lose_context")?.loseContext();
  return /swiftshader|llvmpipe|lavapipe|software/i.test(renderer);
}

const PROPS = ["id", "height_m", "crown_diameter_m", "isolated", "confidence"];

async function main() {
  const { datasets } = await fetchOk("datasets", "json");
  const wanted = params.get("dataset");
  const ds = wanted ? datasets.find((d) => d.name === wanted) : datasets[0];
  if (!ds) throw new Error(wanted ? `no dataset named ${wanted} (see /datasets)` : "no dataset is configured");
  const name = encodeURIComponent(ds.name);
  const [west, south, east, north] = ds.bounds;
  const rect = Cesium.Rectangle.fromDegrees(west, south, east, north);
  const centre = Cesium.Rectangle.center(rect);
  const crsName = ds.crs.name ?? `EPSG:${ds.crs.epsg}`;
  $("dataset").textContent = datasets.length > 1 ? crsName : `${ds.name} · ${crsName}`;
  if (datasets.length > 1) {
    // Several datasets: a picker that reloads the page on the chosen one.
    const pick = document.createElement("select");
    pick.setAttribute("aria-label", "Dataset");
    for (const d of datasets) pick.add(new Option(d.name, d.name, false, d.name === ds.name));
    pick.addEventListener("change", () => {
      const q = new URLSearchParams(window.location.search);
      q.set("dataset", pick.value);
      window.location.search = q.toString();
    });
    $("dataset").prepend(pick, " ");
  }
  $("model").textContent = ds.model_is_network
    ? `points by ${ds.model_version}`
    : `points by ${ds.model_version} (the geometric stand-in, not the trained network)`;

  const { base, ground } = await baseHeight(ds, centre);
  const terrain = {
    trees: heightsTerrain(ds, base, rect, ground),
    surface: heightsTerrain(ds, base, rect, "dsm"),
  };

  const viewer = new Cesium.Viewer("map", {
    baseLayer: false,
    baseLayerPicker: false,
    geocoder: false,
    homeButton: false,
    sceneModePicker: false,
    navigationHelpButton: false,
    animation: false,
    timeline: false,
    fullscreenButton: false,
    infoBox: false,
    selectionIndicator: false,
    scene3DOnly: true,
    terrainProvider: terrain.trees,
    // Draw only when something changed (tiles arrived, the camera moved): idle costs nothing.
    requestRenderMode: true,
    maximumRenderTimeChange: Infinity,
    contextOptions: { webgl: { preserveDrawingBuffer: true } },
    // Cesium's default is 4 samples per pixel.
    msaaSamples: softwareWebGl() ? 1 : 4,
  });
  const scene = viewer.scene;
  scene.globe.baseColor = Cesium.Color.fromCssColorString("#8a8f94");
  scene.globe.depthTestAgainstTerrain = true;
  scene.globe.showGroundAtmosphere = false;
  scene.fog.enabled = false;
  viewer.imageryLayers.addImageryProvider(
    new Cesium.UrlTemplateImageryProvider({
      url: `datasets/${name}/ortho/{z}/{x}/{y}.png`,
      tilingScheme: tiling,
      rectangle: rect,
      minimumLevel: ds.min_zoom,
      // Deeper tiles than the orthophoto's resolution add nothing: Cesium magnifies these.
      maximumLevel: Math.min(ds.ortho_native_zoom ?? ds.max_zoom, ds.max_zoom),
      tileWidth: 256,
      tileHeight: 256,
      credit: `orthophoto: ${ds.name}, served by treeon`,
    }),
  );
  for (const p of Object.values(terrain)) p.errorEvent.addEventListener((e) => report("terrain", e.message));
  viewer.imageryLayers.get(0).imageryProvider.errorEvent.addEventListener((e) => report("orthophoto", e.message));

  const tileset = await Cesium.Cesium3DTileset.fromUrl(`datasets/${name}/tileset.json`, {
    maximumScreenSpaceError: 16,
    pointCloudShading: {
      attenuation: true,
      maximumAttenuation: 4,
      baseResolution: 0.25,
      eyeDomeLighting: true,
      eyeDomeLightingStrength: 0.5,
      eyeDomeLightingRadius: 1.0,
    },
  });
  tileset.tileFailed.addEventListener((e) => report(`tile ${e.url}`, e.message));
  scene.primitives.add(tileset);

  // Oblique, from the south-south-west, the whole region in view.
  const size = Cesium.Cartesian3.distance(
    Cesium.Cartesian3.fromRadians(rect.west, rect.south, base),
    Cesium.Cartesian3.fromRadians(rect.east, rect.north, base),
  );
  const target = Cesium.Cartesian3.fromRadians(centre.longitude, centre.latitude, base);
  viewer.camera.lookAt(
    target,
    new Cesium.HeadingPitchRange(Cesium.Math.toRadians(20), Cesium.Math.toRadians(-32), 0.75 * size),
  );
  viewer.camera.lookAtTransform(Cesium.Matrix4.IDENTITY);

  let selected;
  const pickAt = (x, y) => {
    if (selected) {
      selected.color = Cesium.Color.WHITE;
      selected = undefined;
    }
    const picked = scene.pick(new Cesium.Cartesian2(x, y));
    if (!(picked instanceof Cesium.Cesium3DTileFeature)) {
      $("tree").hidden = true;
      $("hint").hidden = false;
      scene.requestRender();
      return null;
    }
    const props = {};
    for (const p of PROPS) {
      const v = picked.getProperty(p);
      props[p] = typeof v === "bigint" ? v.toString() : v;
    }
    selected = picked;
    picked.color = Cesium.Color.YELLOW;
    $("tree-id").textContent = props.id;
    $("tree-height").textContent = `${props.height_m.toFixed(1)} m`;
    $("tree-crown").textContent = `${props.crown_diameter_m.toFixed(1)} m`;
    $("tree-isolated").textContent = props.isolated ? "yes" : "no";
    $("tree-confidence").textContent = props.confidence.toFixed(2);
    $("tree").hidden = false;
    $("hint").hidden = true;
    scene.requestRender();
    return props;
  };
  const handler = new Cesium.ScreenSpaceEventHandler(scene.canvas);
  handler.setInputAction((e) => pickAt(e.position.x, e.position.y), Cesium.ScreenSpaceEventType.LEFT_CLICK);

  /// Resolves once the globe (terrain + imagery) and the shown tiles are loaded and drawn
  /// in two successive frames.
  const settled = () =>
    new Promise((resolve) => {
      let calm = 0;
      const poke = setInterval(() => scene.requestRender(), 100);
      const off = scene.postRender.addEventListener(() => {
        const done = scene.globe.tilesLoaded && (!tileset.show || tileset.tilesLoaded);
        calm = done ? calm + 1 : 0;
        if (calm >= 2) {
          off();
          clearInterval(poke);
          resolve();
        }
      });
      scene.requestRender();
    });

  let mode = "trees";
  const setMode = async (m) => {
    if (!(m in terrain)) throw new Error(`unknown mode ${m}`);
    window.treeonReady = false;
    mode = m;
    viewer.terrainProvider = terrain[m];
    tileset.show = m === "trees";
    for (const b of document.querySelectorAll(".modes button")) {
      b.setAttribute("aria-pressed", String(b.dataset.mode === m));
    }
    if (m !== "trees") pickAt(-1, -1);
    await settled();
    window.treeonReady = true;
  };
  const showTrees = async (on) => {
    window.treeonReady = false;
    tileset.show = on;
    await settled();
    window.treeonReady = true;
  };
  for (const b of document.querySelectorAll(".modes button")) {
    b.addEventListener("click", () => setMode(b.dataset.mode).catch((e) => report("mode", e)));
  }

  window.treeon = {
    viewer,
    tileset,
    dataset: ds,
    get mode() {
      return mode;
    },
    setMode,
    showTrees,
    pickAt,
    /// Window (CSS pixel) position of a WGS84 point, or null when behind the camera.
    project(lon, lat, h) {
      const p = Cesium.SceneTransforms.worldToWindowCoordinates(scene, Cesium.Cartesian3.fromDegrees(lon, lat, h));
      return p ? { x: p.x, y: p.y } : null;
    },
  };
  await setMode(params.get("mode") === "surface" ? "surface" : "trees");
}

main().catch((e) => report("viewer", e));
