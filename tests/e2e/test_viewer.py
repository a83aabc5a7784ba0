"""End to end: the map viewer at / in a real browser (Debian's headless Chromium, WebGL
through SwiftShader, driven by puppeteer-core: viewer_browser.mjs), and the raster tiles it
draws on (orthophoto XYZ tiles, DSM/DTM heightmaps), decoded here with Pillow and numpy,
independently of GDAL."""

import http.client
import io
import json
import math
import os
import shutil
import struct
import subprocess
import urllib.parse
from pathlib import Path

import numpy as np
import pyproj
import pytest
from PIL import Image

from conftest import BIN, ROOT, start_server
from test_tiles import DEMO_EPSG, tile_bounds_merc, tile_of

VIEWER_DIST = ROOT / "viewer" / "dist"
BROWSER = Path(__file__).with_name("viewer_browser.mjs")
SHIPPED_MODEL = ROOT / "model" / "weights" / "local"  # what `make demo` serves
ll_to_merc = pyproj.Transformer.from_crs(4326, 3857, always_xy=True)
N = 65  # heightmap samples per edge


@pytest.fixture(scope="module")
def viewer_server(demo_data, tmp_path_factory):
    """A server on a copy of the demo region serving the built viewer (viewer/dist), with the
    geometric stand-in: for the raster tiles and the page's files."""
    assert (VIEWER_DIST / "index.html").is_file(), "viewer not built: run `make viewer`"
    d = tmp_path_factory.mktemp("viewer") / "data"
    shutil.copytree(demo_data, d)
    s = start_server(d, args=["--viewer-dir", str(VIEWER_DIST)])
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def network_server(demo_data, tmp_path_factory):
    """The viewer on the shipped network's trees, as a production service runs: the demo's
    leaves first seeded by `treeon seed --model` (the levels of detail and content tiles
    are cut from them), then served."""
    assert (VIEWER_DIST / "index.html").is_file(), "viewer not built: run `make viewer`"
    d = tmp_path_factory.mktemp("viewer-network") / "data"
    shutil.copytree(demo_data, d)
    model = ["--model", str(SHIPPED_MODEL)]
    seed = subprocess.run(
        [str(BIN), "seed", "--data-dir", str(d), *model, "--formats", "glb,json", "--jobs", "2"],
        capture_output=True, text=True, timeout=1200,
    )
    assert seed.returncode == 0, seed.stderr[-4000:]
    report = json.loads(seed.stdout.strip().splitlines()[-1])
    assert report["failed"] == 0 and report["trees"] >= 20, report
    s = start_server(d, args=["--viewer-dir", str(VIEWER_DIST), *model])
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def demo(viewer_server):
    status, body = viewer_server.get_json("/datasets")
    assert status == 200
    return body["datasets"][0]


def trees_of(server):
    """Every tree of the tileset's content tiles, from their GeoJSON inventories."""
    status, ts = server.get_json("/tileset.json?tiling=explicit")
    assert status == 200
    uris = []

    def walk(node):
        if "content" in node and not node.get("children"):  # the leaves: each tree once
            uris.append(node["content"]["uri"])
        for c in node.get("children", []):
            walk(c)

    walk(ts["root"])
    trees = []
    for uri in uris:
        status, fc = server.get_json("/" + uri.replace(".glb", ".json"))
        assert status == 200
        for f in fc["features"]:
            lon, lat, h = f["geometry"]["coordinates"]
            trees.append({"id": f["id"], "lon": lon, "lat": lat, "h": h, **f["properties"]})
    assert len(trees) >= 20
    return trees


@pytest.fixture(scope="module")
def inventory(viewer_server):
    return trees_of(viewer_server)


def centre_tile(demo, z):
    w, s, e, n = demo["bounds"]
    mx, my = ll_to_merc.transform((w + e) / 2, (s + n) / 2)
    return tile_of(mx, my, z)


def png(body):
    img = Image.open(io.BytesIO(body))
    assert img.format == "PNG"
    return img


def heights(body):
    assert len(body) == 4 * N * N
    return np.array(struct.unpack(f"<{N * N}f", body), dtype=np.float64).reshape(N, N)


def error(viewer_server, path):
    status, headers, body = viewer_server.get(path)
    assert headers["content-type"].startswith("application/json"), (path, headers)
    assert headers.get("cache-control") == "no-store"
    return status, json.loads(body)["error"]


# --- the orthophoto tiles ---------------------------------------------------------------


def test_ortho_tile_inside_the_data(viewer_server, demo, inventory):
    z, x, y = centre_tile(demo, 18)
    status, headers, body = viewer_server.get(f"/ortho/{z}/{x}/{y}.png")
    assert status == 200 and headers["content-type"] == "image/png"
    assert headers["cache-control"].startswith("public, max-age=")
    img = png(body)
    assert img.size == (256, 256) and img.mode == "RGBA"
    # 0.3 m orthophoto pixels and 1 m DSM cells at 48.6° N: z19 tiles are as fine.
    assert (demo["ortho_native_zoom"], demo["heights_native_zoom"]) == (19, 19)
    a = np.asarray(img).astype(int)
    assert (a[..., 3] == 255).all(), "a tile inside the data is opaque"
    assert a[..., :3].std() > 10, "the tile has content"
    # Where the inventory puts a tree's apex, the orthophoto shows its crown: greener than
    # the tile on average (fields are brown, yellow or green; crowns a deeper green). The
    # excess green of the chromaticity, (2G − R − B) / (R + G + B), so that dark conifers
    # count as green as bright meadows do.
    west, south, east, north = tile_bounds_merc(z, x, y)
    greenness = (2 * a[..., 1] - a[..., 0] - a[..., 2]) / np.maximum(a[..., :3].sum(-1), 1)
    at_apex = []
    for t in inventory:
        mx, my = ll_to_merc.transform(t["lon"], t["lat"])
        c, r = int((mx - west) / (east - west) * 256), int((north - my) / (north - south) * 256)
        if 2 <= c < 254 and 2 <= r < 254:
            at_apex.append(greenness[r - 1 : r + 2, c - 1 : c + 2].mean())
    assert at_apex, "the centre tile holds trees"
    assert np.mean(at_apex) > greenness.mean() + 0.1, (np.mean(at_apex), greenness.mean())
    # The named route serves the same bytes; a second request is a cache hit, same tag.
    status, h2, named = viewer_server.get(f"/datasets/{demo['name']}/ortho/{z}/{x}/{y}.png")
    assert status == 200 and named == body and h2["etag"] == headers["etag"]
    assert h2["x-treeon-cache"] == "hit"
    status, h3, _ = viewer_server.get(f"/ortho/{z}/{x}/{y}.png", {"If-None-Match": headers["etag"]})
    assert status == 304 and h3["etag"] == headers["etag"]


def test_ortho_children_agree_with_their_parent(viewer_server, demo):
    """The four z19 tiles stitched and halved are the z18 tile: every tile sits where it
    should (a shifted or flipped tile would not match), and JPEG holds the same picture."""
    z, x, y = centre_tile(demo, 18)
    parent = np.asarray(png(viewer_server.get(f"/ortho/{z}/{x}/{y}.png")[2]).convert("RGB")).astype(float)
    mosaic = np.zeros((512, 512, 3))
    for dx in (0, 1):
        for dy in (0, 1):
            status, _, body = viewer_server.get(f"/ortho/{z + 1}/{2 * x + dx}/{2 * y + dy}.png")
            assert status == 200
            mosaic[dy * 256 : dy * 256 + 256, dx * 256 : dx * 256 + 256] = np.asarray(png(body).convert("RGB"))
    halved = mosaic.reshape(256, 2, 256, 2, 3).mean(axis=(1, 3))
    err = np.abs(halved - parent).mean()
    # A one-pixel shift of this texture costs far more than resampling does.
    shifted = np.abs(np.roll(halved, 1, axis=1) - parent).mean()
    assert err < 4.0 and shifted > 1.5 * err, (err, shifted)
    status, headers, body = viewer_server.get(f"/ortho/{z}/{x}/{y}.jpg")
    assert status == 200 and headers["content-type"] == "image/jpeg"
    jpg = Image.open(io.BytesIO(body))
    assert jpg.format == "JPEG" and jpg.size == (256, 256) and jpg.mode == "RGB"
    assert np.abs(np.asarray(jpg).astype(float) - parent).mean() < 6.0
    assert len(body) < len(viewer_server.get(f"/ortho/{z}/{x}/{y}.png")[2]) / 3


def test_ortho_tile_at_the_edge_is_transparent_outside(viewer_server, demo):
    # The middle of the data's west edge (the edge in the dataset CRS, not the WGS84 box).
    w, s, e, n = demo["bounds_crs"]
    to_merc = pyproj.Transformer.from_crs(DEMO_EPSG, 3857, always_xy=True)
    mx, my = to_merc.transform(w, (s + n) / 2)
    z, x, y = tile_of(mx, my, 19)
    west, _, east, _ = tile_bounds_merc(z, x, y)
    col = int((mx - west) / (east - west) * 256)
    status, _, body = viewer_server.get(f"/ortho/{z}/{x}/{y}.png")
    assert status == 200
    a = np.asarray(png(body))[..., 3]
    # West of the data edge: transparent; east of it: opaque (a few pixels of slack for
    # the edge's slant in web mercator).
    if col > 8:
        assert (a[:, : col - 8] == 0).all()
    assert (a[100:156, min(col + 8, 255) :] == 255).all()
    # JPEG: black there instead.
    jpg = np.asarray(Image.open(io.BytesIO(viewer_server.get(f"/ortho/{z}/{x}/{y}.jpg")[2]))).astype(int)
    if col > 8:
        assert jpg[:, : col - 8].max() < 24


@pytest.mark.parametrize(
    "path,status,code",
    [
        ("/ortho/18/0/0.png", 404, "outside_data"),
        ("/ortho/12/2236/1414.png", 404, "zoom_out_of_range"),
        ("/ortho/22/0/0.png", 404, "zoom_out_of_range"),
        ("/ortho/18/143137/90501.gif", 400, "unknown_format"),
        ("/ortho/18/143137/90501.jpeg", 400, "unknown_format"),
        ("/ortho/18/143137/90501", 400, "missing_format"),
        ("/ortho/18/143137/x.png", 400, "invalid_tile"),
        ("/ortho/18/0143137/90501.png", 400, "invalid_tile"),
        ("/ortho/18/262144/0.png", 400, "invalid_tile"),
        ("/ortho/31/0/0.png", 400, "invalid_tile"),
        ("/ortho/18/143137/90501.png?crs=4978", 400, "invalid_query"),
        ("/datasets/nope/ortho/18/143137/90501.png", 404, "unknown_dataset"),
        ("/heights/18/143137/90501.f32?surface=chm", 400, "invalid_query"),
        ("/heights/18/143137/90501.png", 400, "unknown_format"),
        ("/heights/18/0/0.f32", 404, "outside_data"),
        ("/viewer/nope.js", 404, "file_not_found"),
    ],
)
def test_raster_and_viewer_errors(viewer_server, path, status, code):
    assert error(viewer_server, path) == (status, code)


# --- the heightmaps ---------------------------------------------------------------------


def test_heightmaps_follow_the_dsm_and_dtm(viewer_server, demo, inventory):
    z, x, y = centre_tile(demo, 18)
    status, headers, body = viewer_server.get(f"/heights/{z}/{x}/{y}.f32?surface=dtm")
    assert status == 200 and headers["content-type"] == "application/octet-stream"
    dtm = heights(body)
    dsm = heights(viewer_server.get(f"/heights/{z}/{x}/{y}.f32")[2])
    assert np.isfinite(dtm).all() and np.isfinite(dsm).all(), "the centre tile is inside the data"
    assert (dsm >= dtm - 0.05).all(), "the surface is never below the ground"
    assert 0 < np.ptp(dtm) < 60
    assert viewer_server.get(f"/heights/{z}/{x}/{y}.f32?surface=dsm")[2] == viewer_server.get(f"/heights/{z}/{x}/{y}.f32")[2]
    # At a tree's apex the DSM stands about the tree's height above the DTM, and is the
    # apex's height (the inventory's apex = ground + tree height, in the same datum): the
    # z19 heightmaps (samples every ~0.75 m) around the tallest trees.
    checked = 0
    for t in sorted(inventory, key=lambda t: -t["height_m"])[:6]:
        mx, my = ll_to_merc.transform(t["lon"], t["lat"])
        tz, tx, ty = tile_of(mx, my, 19)
        west, south, east, north = tile_bounds_merc(tz, tx, ty)
        c = round((mx - west) / (east - west) * (N - 1))
        r = round((north - my) / (north - south) * (N - 1))
        top = heights(viewer_server.get(f"/heights/{tz}/{tx}/{ty}.f32")[2])
        ground = heights(viewer_server.get(f"/heights/{tz}/{tx}/{ty}.f32?surface=dtm")[2])
        near = top[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2]
        assert abs(np.nanmax(near) - t["h"]) < 0.15 * t["height_m"] + 0.5, (t, near)
        assert np.nanmax(near) - ground[r, c] > 0.7 * t["height_m"], (t, near, ground[r, c])
        checked += 1
    assert checked == 6
    # Edge sharing: the east column of a tile is the west column of its east neighbour.
    east_dtm = heights(viewer_server.get(f"/heights/{z}/{x + 1}/{y}.f32?surface=dtm")[2])
    both = np.isfinite(east_dtm[:, 0]) & np.isfinite(dtm[:, -1])
    assert both.sum() > N // 2
    assert np.abs(east_dtm[both, 0] - dtm[both, -1]).max() < 0.01


def test_heightmap_at_the_edge_is_nan_outside(viewer_server, demo):
    w, s, e, n = demo["bounds"]
    mx, my = ll_to_merc.transform(e, (s + n) / 2)
    z, x, y = tile_of(mx, my, 18)
    h = heights(viewer_server.get(f"/heights/{z}/{x}/{y}.f32?surface=dtm")[2])
    assert np.isnan(h[:, -1]).all() and np.isfinite(h[:, 0]).any()


def test_two_datasets_one_without_dtm(demo_region, tmp_path):
    """The short routes serve the first dataset, the named ones each; a DSM-only dataset
    lists no dtm surface and answers no_dtm for it (the viewer then puts its trees on the
    DSM)."""
    region, _ = demo_region
    (tmp_path / "two.toml").write_text(
        f"""
[[datasets]]
name = "alpha"
orthophoto = "{region / 'ortho.tif'}"
dsm = "{region / 'dsm.tif'}"
dtm = "{region / 'dtm.tif'}"

[[datasets]]
name = "beta"
orthophoto = "{region / 'ortho.tif'}"
dsm = "{region / 'dsm.tif'}"
"""
    )
    s = start_server(tmp_path / "data", args=["--config", str(tmp_path / "two.toml"), "--viewer-dir", str(VIEWER_DIST)])
    try:
        _, body = s.get_json("/datasets")
        by_name = {d["name"]: d for d in body["datasets"]}
        assert by_name["alpha"]["height_surfaces"] == ["dsm", "dtm"]
        assert by_name["beta"]["height_surfaces"] == ["dsm"]
        assert by_name["beta"]["ortho"] == "/datasets/beta/ortho/{z}/{x}/{y}.png"
        z, x, y = centre_tile(by_name["alpha"], 18)
        short = s.get(f"/ortho/{z}/{x}/{y}.jpg")[2]
        assert s.get(f"/datasets/alpha/ortho/{z}/{x}/{y}.jpg")[2] == short
        assert s.get(f"/datasets/beta/ortho/{z}/{x}/{y}.jpg")[2] == short, "the same orthophoto"
        assert error(s, f"/datasets/beta/heights/{z}/{x}/{y}.f32?surface=dtm") == (404, "no_dtm")
        assert s.get(f"/datasets/beta/heights/{z}/{x}/{y}.f32")[0] == 200
        assert s.get(f"/heights/{z}/{x}/{y}.f32?surface=dtm")[0] == 200
    finally:
        assert s.stop() == 0, s.log()


# --- the page and its files -------------------------------------------------------------


def test_page_and_assets_are_served_offline_ready(viewer_server):
    status, headers, body = viewer_server.get("/")
    assert status == 200 and headers["content-type"].startswith("text/html")
    assert headers["cache-control"] == "no-cache" and headers["etag"].startswith('"')
    page = body.decode()
    assert "viewer/cesium/Cesium.js" in page and "CESIUM_BASE_URL" in page
    status, _, _ = viewer_server.get("/", {"If-None-Match": headers["etag"]})
    assert status == 304
    # The page and its script name no other host: everything comes from this server.
    script = viewer_server.get("/viewer/treeon.js")[2].decode()
    for text in (page, script):
        assert "http://" not in text and "https://" not in text
    # Cesium's bundle, precompressed: brotli when accepted, identity otherwise.
    status, headers, br = viewer_server.get("/viewer/cesium/Cesium.js", {"Accept-Encoding": "br"})
    assert status == 200 and headers["content-encoding"] == "br"
    assert "accept-encoding" in headers["vary"].lower()
    assert headers["etag"].endswith('-br"')
    assert headers["cache-control"].startswith("public, max-age=")
    status, headers, plain = viewer_server.get("/viewer/cesium/Cesium.js")
    assert status == 200 and "content-encoding" not in headers and len(plain) > 3 * len(br)
    for f in ["cesium/Workers/createVerticesFromHeightmap.js", "cesium/Widgets/widgets.css", "cesium/Assets/approximateTerrainHeights.json"]:
        assert viewer_server.get("/viewer/" + f)[0] == 200, f
    # No way out of the viewer folder.
    host, port = urllib.parse.urlsplit(viewer_server.url).netloc.split(":")
    for path in ["/viewer/../Cargo.toml", "/viewer/%2e%2e/%2e%2e/Cargo.toml", "/viewer/..%2f..%2fCargo.toml"]:
        conn = http.client.HTTPConnection(host, int(port), timeout=30)
        conn.request("GET", path)
        r = conn.getresponse()
        assert r.status == 404, path
        assert json.loads(r.read())["error"] == "file_not_found"
        conn.close()


# --- the viewer in Chromium -------------------------------------------------------------


def greenish(p):
    return (p[..., 1] > p[..., 0]) & (p[..., 1] >= p[..., 2])


def test_viewer_renders_the_networks_trees_in_chromium(network_server, artifacts, tmp_path):
    """The page on the shipped network's trees; the browser's timings (`trees_ready_s`, the
    first frame with every tree drawn) are kept in tests/artifacts/viewer/result.json."""
    viewer_server = network_server
    inventory = trees_of(network_server)
    assert shutil.which("node"), "node missing: make deps-test"
    chromium = shutil.which("chromium")
    assert chromium, "chromium missing: make deps-test (apt chromium)"
    assert (ROOT / "tests" / "node_modules" / "puppeteer-core").is_dir(), "run `make deps-test` (npm ci in tests/)"
    out = artifacts / "viewer"
    out.mkdir(parents=True, exist_ok=True)
    apexes = tmp_path / "apexes.json"
    apexes.write_text(json.dumps([{k: t[k] for k in ("id", "lon", "lat", "h")} for t in inventory]))
    run = subprocess.run(
        ["node", str(BROWSER), viewer_server.url + "/", str(out), str(apexes)],
        capture_output=True, text=True, timeout=900, env={**os.environ, "CHROMIUM": chromium},
    )
    assert run.returncode == 0, run.stderr[-4000:]
    r = json.loads(run.stdout.strip().splitlines()[-1])
    (out / "result.json").write_text(json.dumps(r, indent=1))
    # Offline and clean: nothing but this server asked, nothing failed, nothing logged.
    assert r["offline_violations"] == []
    assert r["failed_requests"] == []
    assert r["console_errors"] == [] and r["page_errors"] == [] and r["errors_in_page"] == []
    assert r["timings"]["trees_ready_s"] < 300
    # No raster tile deeper than the rasters' resolution was asked for (the viewer
    # magnifies those), and the trees came from the implicit tileset's content zooms (the
    # levels of detail down to the leaves), found through its subtrees.
    _, body = viewer_server.get_json("/datasets")
    ds = body["datasets"][0]
    # The network's trees, and the page says so.
    assert ds["model_is_network"] is True
    assert r["model_text"] == f"points by {ds['model_version']}", r["model_text"]
    assert r["max_zoom"]["ortho"] <= ds["ortho_native_zoom"] and r["max_zoom"]["heights"] <= ds["heights_native_zoom"]
    assert ds["tileset_zoom"] - 2 <= r["max_zoom"]["trees"] <= ds["tileset_zoom"]
    assert r.get("subtrees", 0) >= 5

    trees = np.asarray(Image.open(out / "trees.png").convert("RGB")).astype(int)
    bare = np.asarray(Image.open(out / "bare.png").convert("RGB")).astype(int)
    surface = np.asarray(Image.open(out / "surface.png").convert("RGB")).astype(int)
    h, w, _ = trees.shape
    assert (w, h) == (1024, 640)
    changed = np.abs(trees - bare).sum(axis=-1) > 40
    # Tree-coloured pixels where the trees stand: just below each visible apex (inside the
    # crown, in screen space), the render with trees differs from the one without and is
    # greenish. The panel (top left) and the credits (bottom) are left out.
    visible, hit = 0, 0
    for a in r["projected"]:
        x, y = a["x"], a["y"]
        if x is None or not (4 <= x < w - 4 and 0 <= y < h - 30) or (x < 300 and y < 250):
            continue
        visible += 1
        xi, yi = int(round(x)), int(round(y))
        win = (slice(yi, yi + 10), slice(xi - 3, xi + 4))
        if (changed[win] & greenish(trees[win])).any():
            hit += 1
    assert visible >= 20, visible
    assert hit >= 0.9 * visible, (hit, visible)
    # …and the trees are most of what differs: the changed pixels are mostly greenish.
    assert changed.sum() > 2000 and (changed & greenish(trees)).sum() > 0.6 * changed.sum()
    # The 2.5D toggle shows another picture: the DSM's blobs instead of the trees.
    assert r["mode_after_toggle"] == "surface"
    assert (np.abs(surface - trees).sum(axis=-1) > 40).sum() > 1000
    assert (np.abs(surface - bare).sum(axis=-1) > 40).sum() > 1000
    # A click on a tree shows that tree's properties, as the inventory has them.
    assert r["pick"], "no click picked a tree"
    panel = r["pick"]["panel"]
    tree = next(t for t in inventory if str(t["id"]) == panel["id"])
    assert panel["height"] == f"{tree['height_m']:.1f} m"
    assert panel["crown"] == f"{tree['crown_diameter_m']:.1f} m"
    assert panel["isolated"] == ("yes" if tree["isolated"] else "no")
    assert panel["confidence"] == f"{tree['confidence']:.2f}"
    # The click landed near that tree's apex on screen.
    apex = next(a for a in r["projected"] if a["id"] == tree["id"])
    assert math.hypot(apex["x"] - r["pick"]["clicked"]["x"], apex["y"] - r["pick"]["clicked"]["y"]) < 40
