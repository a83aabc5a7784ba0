"""End to end: tiles over real HTTP, read back with laspy/lazrs, positions checked with pyproj."""

import io
import json
import math
import urllib.error

import laspy
import numpy as np
import pyproj
import pytest

HALF = math.pi * 6378137.0
DEMO_EPSG = 31287

to_merc = pyproj.Transformer.from_crs(DEMO_EPSG, 3857, always_xy=True)
from_merc = pyproj.Transformer.from_crs(3857, DEMO_EPSG, always_xy=True)


def tile_of(mx, my, z):
    size = 2 * HALF / 2**z
    return z, int((mx + HALF) // size), int((HALF - my) // size)


def tile_bounds_merc(z, x, y):
    size = 2 * HALF / 2**z
    west, north = -HALF + x * size, HALF - y * size
    return west, north - size, west + size, north


def tile_footprint(z, x, y):
    """The tile's bounds in the dataset CRS (pyproj, densified edges)."""
    return from_merc.transform_bounds(*tile_bounds_merc(z, x, y), densify_pts=21)


def isolated_tile(trees, z=18):
    """A tile holding an isolated ground-truth tree well inside it."""
    for t in sorted(trees, key=lambda t: -t["height_m"]):
        if t["layout"] != "isolated":
            continue
        mx, my = to_merc.transform(t["x"], t["y"])
        tile = tile_of(mx, my, z)
        w, s, e, n = tile_bounds_merc(*tile)
        if min(mx - w, e - mx, my - s, n - my) > 10:
            return tile, t
    raise AssertionError("no isolated tree well inside a tile")


def read_las(body):
    return laspy.read(io.BytesIO(body))


def test_datasets_lists_the_demo(server, demo_region):
    status, body = server.get_json("/datasets")
    assert status == 200
    [ds] = body["datasets"]
    assert ds["name"] == "demo"
    assert ds["crs"]["epsg"] == DEMO_EPSG
    assert pyproj.CRS.from_wkt(ds["crs"]["wkt"]).to_epsg() == DEMO_EPSG
    assert ds["min_zoom"] <= 18 <= ds["max_zoom"]
    assert ds["model_version"].startswith("standin-geometric/")
    w, s, e, n = ds["bounds"]
    # Every ground-truth tree lies inside the advertised WGS84 bounds.
    to_ll = pyproj.Transformer.from_crs(DEMO_EPSG, 4326, always_xy=True)
    _, trees = demo_region
    for t in trees:
        lon, lat = to_ll.transform(t["x"], t["y"])
        assert w <= lon <= e and s <= lat <= n


@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_tile_with_trees(server, demo_region, fmt, artifacts):
    _, trees = demo_region
    (z, x, y), gt = isolated_tile(trees)
    status, headers, body = server.get(f"/trees/{z}/{x}/{y}.{fmt}")
    assert status == 200, body[:300]
    assert headers["content-type"] == ("application/vnd.las" if fmt == "las" else "application/vnd.laszip")
    assert "stand-in" in headers["x-treeon-model"]
    (artifacts / f"demo-tile-{z}-{x}-{y}.{fmt}").write_bytes(body)

    las = read_las(body)
    assert las.header.version.major == 1 and las.header.version.minor == 4
    assert las.header.point_format.id == 7
    n = len(las.points)
    assert n > 1000, n
    # Colours are set and vary (foliage lit and shaded, bark).
    rgb = np.stack([las.red, las.green, las.blue], axis=1)
    assert rgb.max() > 0 and len(np.unique(rgb, axis=0)) > 50
    # The CRS is present and is the dataset's.
    assert las.header.parse_crs().to_epsg() == DEMO_EPSG
    # Per-point tree ids; as many trees as the header says.
    ids = np.unique(np.asarray(las.tree_id))
    assert len(ids) == int(headers["x-treeon-trees"]) >= 1
    assert 0 not in ids
    # Every point lies inside the tile's footprint widened by the largest crown radius.
    margin = max(t["crown_radius_m"] for t in trees) + 1.0
    w, s, e, nn = tile_footprint(z, x, y)
    xs, ys, zs = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)
    assert xs.min() >= w - margin and xs.max() <= e + margin
    assert ys.min() >= s - margin and ys.max() <= nn + margin
    # Points stand on the ground and reach up to the tallest tree of the tile.
    assert zs.min() >= gt["ground_z"] - 15 and zs.max() <= gt["ground_z"] + 60
    # The chosen ground-truth tree is one of the tile's trees: some tree's points centre on it.
    near = [i for i in ids if math.hypot(xs[las.tree_id == i].mean() - gt["x"], ys[las.tree_id == i].mean() - gt["y"]) < 2.0]
    assert near, "the isolated tree at %.1f, %.1f is missing" % (gt["x"], gt["y"])
    # Each tree's apex lies inside the tile (a tree belongs to the tile holding its apex).
    for i in ids:
        sel = las.tree_id == i
        top = np.argmax(zs[sel])
        mx, my = to_merc.transform(xs[sel][top], ys[sel][top])
        tw, ts, te, tn = tile_bounds_merc(z, x, y)
        # The highest point is within a cell of the apex.
        assert tw - 1.5 <= mx <= te + 1.5 and ts - 1.5 <= my <= tn + 1.5


def test_las_and_laz_hold_the_same_points(server, demo_region):
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    a = read_las(server.get(f"/trees/{z}/{x}/{y}.las")[2])
    b = read_las(server.get(f"/trees/{z}/{x}/{y}.laz")[2])
    assert len(a.points) == len(b.points)
    assert np.array_equal(np.asarray(a.X), np.asarray(b.X))
    assert np.array_equal(np.asarray(a.tree_id), np.asarray(b.tree_id))


def test_same_tile_twice_is_identical(server, demo_region):
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    assert server.get(f"/trees/{z}/{x}/{y}.las")[2] == server.get(f"/trees/{z}/{x}/{y}.las")[2]


def test_empty_tile_is_a_valid_las(server):
    # Vienna's Stephansdom: far outside the demo region.
    mx, my = pyproj.Transformer.from_crs(4326, 3857, always_xy=True).transform(16.3731, 48.2083)
    z, x, y = tile_of(mx, my, 18)
    status, headers, body = server.get(f"/trees/{z}/{x}/{y}.las")
    assert status == 200
    las = read_las(body)
    assert len(las.points) == 0
    assert headers["x-treeon-trees"] == "0"


def test_treeless_tile_inside_the_region_is_empty(server, demo_region):
    # A z20 tile inside the region whose neighbourhood holds no ground-truth tree.
    _, trees = demo_region
    w, s, e, n = (min(t["x"] for t in trees), min(t["y"] for t in trees), max(t["x"] for t in trees), max(t["y"] for t in trees))
    for gx in range(10):
        for gy in range(10):
            px, py = w + (e - w) * gx / 9, s + (n - s) * gy / 9
            if all(math.hypot(t["x"] - px, t["y"] - py) > 60 for t in trees):
                z, x, y = tile_of(*to_merc.transform(px, py), 20)
                status, headers, body = server.get(f"/trees/{z}/{x}/{y}.las")
                assert status == 200
                assert headers["x-treeon-trees"] == "0"
                las = read_las(body)
                assert len(las.points) == 0
                assert las.header.mins.tolist() == [0.0, 0.0, 0.0] and las.header.maxs.tolist() == [0.0, 0.0, 0.0]
                return
    pytest.fail("no treeless spot in the demo region")


def test_other_methods_and_bad_bytes_give_json_errors(server):
    import urllib.request

    req = urllib.request.Request(server.url + "/trees/18/143137/90501.las", method="POST", data=b"x")
    try:
        urllib.request.urlopen(req, timeout=30)
        raise AssertionError("POST succeeded")
    except urllib.error.HTTPError as e:
        assert e.code == 405
        assert json.loads(e.read())["error"] == "method_not_allowed"
    status, headers, body = server.get("/trees/18/%FF/1.las")
    assert status == 400 and json.loads(body)["error"] == "invalid_path"


@pytest.mark.parametrize(
    "path,status,code",
    [
        ("/trees/abc/1/1.las", 400, "invalid_tile"),
        ("/trees/18/-5/1.las", 400, "invalid_tile"),
        ("/trees/18/1/1.5.las", 400, "invalid_tile"),
        ("/trees/18/262144/0.las", 400, "invalid_tile"),
        ("/trees/40/0/0.las", 400, "invalid_tile"),
        ("/trees/18/99999999999999999999999/0.las", 400, "invalid_tile"),
        ("/trees/18/143137/90501.png", 400, "unknown_format"),
        ("/trees/18/143137/90501", 400, "missing_format"),
        ("/trees/018/143137/90501.las", 400, "invalid_tile"),
        ("/trees/+18/143137/90501.las", 400, "invalid_tile"),
        ("/trees/5/17/11.las", 404, "zoom_out_of_range"),
        ("/trees/23/0/0.las", 404, "zoom_out_of_range"),
        ("/datasets/nope/trees/18/1/1.las", 404, "unknown_dataset"),
        ("/no/such/route", 404, "not_found"),
    ],
)
def test_bad_paths_give_json_errors(server, path, status, code):
    got, headers, body = server.get(path)
    assert got == status, body
    assert headers["content-type"].startswith("application/json")
    err = json.loads(body)
    assert err["error"] == code
    assert isinstance(err["message"], str) and err["message"]


def test_named_dataset_route_matches_default(server, demo_region):
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    assert server.get(f"/datasets/demo/trees/{z}/{x}/{y}.las")[2] == server.get(f"/trees/{z}/{x}/{y}.las")[2]


def test_health_ready_and_metrics(server, demo_region):
    status, body = server.get_json("/healthz")
    assert status == 200 and body["status"] == "ok"
    status, body = server.get_json("/readyz")
    assert status == 200 and body["status"] == "ready"
    assert {c["check"] for c in body["checks"]} == {"rasters", "model", "data_dir_writable"}
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    assert server.get(f"/trees/{z}/{x}/{y}.las")[0] == 200
    server.get("/trees/abc/1/1.las")
    status, headers, body = server.get("/metrics")
    assert status == 200 and headers["content-type"].startswith("text/plain")
    text = body.decode()
    values = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, v = line.rpartition(" ")
            values[key] = float(v)
    assert values['treeon_http_requests_total{route="/trees/{z}/{x}/{file}",status="200"}'] >= 1
    assert values['treeon_http_requests_total{route="/trees/{z}/{x}/{file}",status="400"}'] >= 1
    assert values['treeon_tiles_computed_total{dataset="demo",format="las"}'] >= 1
    assert values['treeon_trees_reconstructed_total{dataset="demo"}'] >= 1
    assert values['treeon_http_request_duration_seconds_count{route="/trees/{z}/{x}/{file}"}'] >= 2
    for stage in ["read", "segment", "prepare", "infer", "encode"]:
        assert values['treeon_tile_stage_duration_seconds_count{stage="%s"}' % stage] >= 1
    assert any(k.startswith("treeon_model_info{") for k in values)


def test_request_ids_are_echoed(server):
    _, headers, _ = server.get("/healthz", headers={"x-request-id": "abc-123"})
    assert headers["x-request-id"] == "abc-123"
    _, headers, _ = server.get("/healthz")
    assert len(headers["x-request-id"]) == 36
