"""End to end: the 3D Tiles (glb + tileset.json), GeoJSON and reprojected LAS formats over
real HTTP, checked with independent readers: the Khronos glTF validator (npm), a glb parser
written here (struct + json + numpy), pyproj, laspy, GDAL's ogrinfo and shapely."""

import io
import json
import math
import re
import struct
import subprocess
import urllib.parse
from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest
import shapely.geometry

from test_tiles import DEMO_EPSG, isolated_tile, tile_bounds_merc, tile_of

VALIDATOR = Path(__file__).with_name("validate_gltf.js")
DECODER = Path(__file__).with_name("decode_meshopt.mjs")

ecef_to_ll = pyproj.Transformer.from_crs(4978, 4979, always_xy=True)
ds_to_ll = pyproj.Transformer.from_crs(DEMO_EPSG, 4326, always_xy=True)
ll_to_ecef = pyproj.Transformer.from_crs(4979, 4978, always_xy=True)
ds_to_merc = pyproj.Transformer.from_crs(DEMO_EPSG, 3857, always_xy=True)
merc_to_ll = pyproj.Transformer.from_crs(3857, 4326, always_xy=True)


def validate(paths):
    """Runs gltf-validator on the files: one report dict per file."""
    assert (VALIDATOR.parents[1] / "node_modules" / "gltf-validator").is_dir(), "run `make deps-test` (npm ci in tests/)"
    out = subprocess.run(["node", str(VALIDATOR), *map(str, paths)], check=True, capture_output=True, text=True, timeout=600)
    reports = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
    assert len(reports) == len(paths)
    return reports


def decode_glbs(paths):
    """Plain glbs (bytes) of meshopt-compressed ones, decoded by meshoptimizer's own decoder
    (npm): their paths with `.plain.glb`."""
    outs = [p.with_suffix(".plain.glb") for p in paths]
    args = [str(a) for pair in zip(paths, outs) for a in pair]
    subprocess.run(["node", str(DECODER), *args], check=True, capture_output=True, text=True, timeout=600)
    return outs


def validate_content(paths):
    """Validates content glbs as served (no errors; the validator does not know
    EXT_meshopt_compression, which it reports as an unsupported extension) and decoded (no
    errors, no warnings); returns the decoded files."""
    plain = decode_glbs(paths)
    reports = validate([*paths, *plain])
    for rep in reports[: len(paths)]:
        assert rep["numErrors"] == 0, rep
    for rep in reports[len(paths) :]:
        assert rep["numErrors"] == 0 and rep["numWarnings"] == 0, rep
    return plain


def near(points, ref, tol=0.01):
    """Whether every row of `points` lies within `tol` (each axis) of some row of `ref`."""
    cells = {}
    for i, k in enumerate(map(tuple, np.floor(ref / tol).astype(np.int64))):
        cells.setdefault(k, []).append(i)
    for p in points:
        k = np.floor(p / tol).astype(np.int64)
        found = False
        for d in np.ndindex(3, 3, 3):
            for j in cells.get(tuple(k + np.array(d) - 1), ()):
                if np.abs(ref[j] - p).max() <= tol:
                    found = True
                    break
            if found:
                break
        if not found:
            return False
    return True


def parse_glb(body):
    """(gltf JSON, BIN chunk) of a glb, checking the container layout."""
    magic, version, length = struct.unpack_from("<4sII", body, 0)
    assert magic == b"glTF" and version == 2 and length == len(body)
    jlen, jtype = struct.unpack_from("<I4s", body, 12)
    assert jtype == b"JSON" and jlen % 4 == 0
    doc = json.loads(body[20 : 20 + jlen])
    off = 20 + jlen
    if off == len(body):
        return doc, b""
    blen, btype = struct.unpack_from("<I4s", body, off)
    assert btype == b"BIN\0" and blen % 4 == 0 and off + 8 + blen == len(body)
    return doc, body[off + 8 :]


DTYPES = {5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5126: np.float32}
WIDTH = {"SCALAR": 1, "VEC3": 3}


def accessor(doc, binary, i):
    a = doc["accessors"][i]
    v = doc["bufferViews"][a["bufferView"]]
    dtype = np.dtype(DTYPES[a["componentType"]])
    n = WIDTH[a["type"]]
    stride = v.get("byteStride", n * dtype.itemsize)
    start = v.get("byteOffset", 0) + a.get("byteOffset", 0)
    assert start % 4 == 0 and stride % 4 == 0
    arr = np.ndarray((a["count"], n), dtype=dtype, buffer=binary, offset=start, strides=(stride, dtype.itemsize))
    return a, arr.copy()


def view_bytes(doc, binary, i):
    v = doc["bufferViews"][i]
    o = v.get("byteOffset", 0)
    return binary[o : o + v["byteLength"]]


def glb_points(doc, binary):
    """ECEF positions (dequantized as a glTF client does, y-up undone) and linear colours."""
    prim = doc["meshes"][0]["primitives"][0]
    a, q = accessor(doc, binary, prim["attributes"]["POSITION"])
    assert a["componentType"] == 5122 and a["normalized"]
    node = doc["nodes"][0]
    t, s = np.array(node["translation"]), np.array(node["scale"])
    g = t + s * np.maximum(q / 32767.0, -1.0)
    ecef = np.stack([g[:, 0], -g[:, 2], g[:, 1]], axis=1)
    _, c = accessor(doc, binary, prim["attributes"]["COLOR_0"])
    return ecef, c / 65535.0


def metadata(doc, binary):
    """Feature ids per point and the property table's columns."""
    prim = doc["meshes"][0]["primitives"][0]
    [fid] = prim["extensions"]["EXT_mesh_features"]["featureIds"]
    _, ids = accessor(doc, binary, prim["attributes"]["_FEATURE_ID_%d" % fid["attribute"]])
    table = doc["extensions"]["EXT_structural_metadata"]["propertyTables"][fid["propertyTable"]]
    props = table["properties"]
    count = table["count"]
    cols = {
        "id": np.frombuffer(view_bytes(doc, binary, props["id"]["values"]), dtype="<u8"),
        "height_m": np.frombuffer(view_bytes(doc, binary, props["height_m"]["values"]), dtype="<f4"),
        "crown_diameter_m": np.frombuffer(view_bytes(doc, binary, props["crown_diameter_m"]["values"]), dtype="<f4"),
        "confidence": np.frombuffer(view_bytes(doc, binary, props["confidence"]["values"]), dtype="<f4"),
    }
    bits = np.frombuffer(view_bytes(doc, binary, props["isolated"]["values"]), dtype=np.uint8)
    cols["isolated"] = np.array([(bits[i // 8] >> (i % 8)) & 1 for i in range(count)], dtype=bool)
    return fid, ids[:, 0], count, cols


def srgb_to_linear(c):
    c = c / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def to_ecef_like_treeon(x, y, z):
    """Dataset CRS → lon/lat (2D), raw raster height as ellipsoidal height → ECEF."""
    lon, lat = ds_to_ll.transform(x, y)
    return np.stack(ll_to_ecef.transform(lon, lat, z), axis=1)


@pytest.fixture(scope="module")
def demo_tile(demo_region):
    _, trees = demo_region
    return isolated_tile(trees)[0]


def test_glb_tile(server, demo_tile, artifacts, tmp_path):
    z, x, y = demo_tile
    status, headers, body = server.get(f"/trees/{z}/{x}/{y}.glb")
    assert status == 200, body[:300]
    assert headers["content-type"] == "model/gltf-binary"
    (artifacts / f"demo-tile-{z}-{x}-{y}.glb").write_bytes(body)
    f = tmp_path / "tile.glb"
    f.write_bytes(body)
    [plain] = validate_content([f])
    served, _ = parse_glb(body)
    assert {"KHR_mesh_quantization", "EXT_meshopt_compression"} <= set(served["extensionsRequired"])
    doc, binary = parse_glb(plain.read_bytes())
    assert doc["asset"]["version"] == "2.0"
    ecef, linear = glb_points(doc, binary)

    # Feature ids and the property table agree with each other and with the tree count.
    fid, ids, count, cols = metadata(doc, binary)
    trees = int(headers["x-treeon-trees"])
    assert trees >= 1
    assert fid["featureCount"] == count == trees
    assert sorted(np.unique(ids).astype(int).tolist()) == list(range(count))
    assert len(ids) == len(ecef)
    assert all(len(c) >= count for c in cols.values())
    assert np.all(cols["height_m"][:count] > 2) and np.all(cols["crown_diameter_m"][:count] > 0)
    assert np.all((cols["confidence"][:count] >= 0) & (cols["confidence"][:count] <= 1))
    assert cols["isolated"].all()  # the demo serves isolated trees only

    # The leaf's points: each tree's LAS points thinned (to one per 0.4 m voxel), in the
    # tree order of the LAS; compressed to at most 0.2 MB per tree.
    las = laspy.read(io.BytesIO(server.get(f"/trees/{z}/{x}/{y}.las")[2]))
    assert 0 < len(ecef) < len(las.points)
    assert len(body) <= 200_000 * trees, (len(body), trees)
    las_ids = np.asarray(las.tree_id)
    glb_ids = cols["id"][:count][ids.astype(int)]
    assert [int(i) for i in dict.fromkeys(glb_ids)] == [int(i) for i in dict.fromkeys(las_ids)]
    las_ecef = to_ecef_like_treeon(np.asarray(las.x), np.asarray(las.y), np.asarray(las.z))
    r = np.linalg.norm(ecef, axis=1)
    assert r.min() > 6.36e6 and r.max() < 6.37e6
    srgb_all = np.stack([las.red, las.green, las.blue], axis=1) / 257.0
    for tree in np.unique(las_ids):
        g, l = glb_ids == tree, las_ids == tree
        assert 0.05 * l.sum() < g.sum() < l.sum()
        # 2 mm quantization + 1 mm LAS scale
        assert near(ecef[g], las_ecef[l], 0.01), tree
    # Colours: the LAS sRGB, linearised (the colours of kept points are LAS colours).
    lin = srgb_to_linear(srgb_all)
    assert near(linear, lin, 1e-4)
    # Properties carry the ids of the GeoJSON inventory too.
    status, _, gj = server.get(f"/trees/{z}/{x}/{y}.json")
    inventory = {f["properties"]["id"]: f["properties"] for f in json.loads(gj)["features"]}
    for i in range(count):
        p = inventory[int(cols["id"][i])]
        assert abs(p["height_m"] - cols["height_m"][i]) < 0.01
        assert p["isolated"] == bool(cols["isolated"][i])


def test_empty_glb_is_valid(server, tmp_path):
    mx, my = pyproj.Transformer.from_crs(4326, 3857, always_xy=True).transform(16.3731, 48.2083)
    z, x, y = tile_of(mx, my, 18)
    status, headers, body = server.get(f"/trees/{z}/{x}/{y}.glb")
    assert status == 200 and headers["x-treeon-trees"] == "0"
    assert headers["content-type"] == "model/gltf-binary"
    f = tmp_path / "empty.glb"
    f.write_bytes(body)
    [report] = validate([f])
    assert report["numErrors"] == 0, report["messages"]
    doc, binary = parse_glb(body)
    assert "meshes" not in doc and binary == b""


def walk(node, parent=None, leaves=None, contents=None):
    """Checks the 3D Tiles rules on the subtree; returns the leaves (every node with content
    goes to `contents`)."""
    leaves = [] if leaves is None else leaves
    r = node["boundingVolume"]["region"]
    assert len(r) == 6 and r[0] < r[2] and r[1] < r[3] and r[4] < r[5]
    assert -math.pi <= r[0] and r[2] <= math.pi and -math.pi / 2 <= r[1] and r[3] <= math.pi / 2
    assert node["refine"] == "REPLACE"
    if "content" in node and contents is not None:
        contents.append(node)
    if parent is not None:
        pr = parent["boundingVolume"]["region"]
        assert pr[0] <= r[0] and pr[1] <= r[1] and pr[2] >= r[2] and pr[3] >= r[3], (pr, r)
        assert pr[4] <= r[4] and pr[5] >= r[5]
        assert node["geometricError"] < parent["geometricError"]
    kids = node.get("children", [])
    if not kids:
        # The leaves' point spacing (the demo's point_spacing_m).
        assert node["geometricError"] == pytest.approx(0.4)
        assert "content" in node
        leaves.append(node)
    for c in kids:
        walk(c, node, leaves, contents)
    return leaves


def parse_subtree(body):
    """(JSON, binary chunk) of a binary subtree file, checking its header and padding."""
    magic, version, jlen, blen = struct.unpack_from("<4sIQQ", body, 0)
    assert magic == b"subt" and version == 1 and jlen % 8 == 0 and blen % 8 == 0
    assert len(body) == 24 + jlen + blen
    doc = json.loads(body[24 : 24 + jlen])
    assert doc["buffers"] == [{"byteLength": blen}]
    return doc, body[24 + jlen :]


def subtree_bits(doc, binary, avail, n):
    """An availability (constant or bitstream, bit i = byte i // 8, bit i % 8) as n bools."""
    if "constant" in avail:
        return [bool(avail["constant"])] * n
    v = doc["bufferViews"][avail["bitstream"]]
    assert v["byteOffset"] % 8 == 0 and v["byteLength"] == (n + 7) // 8
    b = binary[v["byteOffset"] : v["byteOffset"] + v["byteLength"]]
    out = [bool((b[i // 8] >> (i % 8)) & 1) for i in range(n)]
    assert sum(out) == avail.get("availableCount", sum(out))
    return out


def demorton(m):
    """(x, y) of a Morton index (x in the even bits)."""
    x = y = 0
    for bit in range(16):
        x |= ((m >> (2 * bit)) & 1) << bit
        y |= ((m >> (2 * bit + 1)) & 1) << bit
    return x, y


def walk_implicit(server, prefix):
    """Reads the implicit tileset at {prefix}tileset.json and every subtree it makes
    available (3D Tiles 1.1, quadtree of the geographic root, y from the south): {(z, x, y):
    (region, error, content)} of every available tile, checking the availability rules."""
    status, _, body = server.get(prefix + "tileset.json")
    assert status == 200
    ts = json.loads(body)
    root = ts["root"]
    it = root["implicitTiling"]
    assert it["subdivisionScheme"] == "QUADTREE" and root["refine"] == "REPLACE"
    assert root["boundingVolume"]["region"][:4] == [-math.pi, -math.pi / 2, math.pi, math.pi / 2]
    props = ts["schema"]["classes"]["tile"]["properties"]
    assert props["region"]["semantic"] == "TILE_BOUNDING_REGION" and props["region"]["count"] == 6
    assert props["geometricError"]["semantic"] == "TILE_GEOMETRIC_ERROR"
    n, levels = it["subtreeLevels"], it["availableLevels"]
    template = it["subtrees"]["uri"]
    tiles, queue = {}, [(0, 0, 0)]
    while queue:
        z0, x0, y0 = queue.pop()
        uri = template.replace("{level}", str(z0)).replace("{x}", str(x0)).replace("{y}", str(y0))
        status, h, body = server.get(prefix + uri)
        assert status == 200 and h["content-type"] == "application/octet-stream", (uri, body[:200])
        doc, binary = parse_subtree(body)
        count = (4**n - 1) // 3
        avail = subtree_bits(doc, binary, doc["tileAvailability"], count)
        content = subtree_bits(doc, binary, doc["contentAvailability"][0], count)
        child = subtree_bits(doc, binary, doc["childSubtreeAvailability"], 4**n)
        assert avail[0], "a subtree made available has its root tile"
        table = doc["propertyTables"][doc["tileMetadata"]]
        assert table["class"] == "tile" and table["count"] == sum(avail)

        def values(name):
            v = doc["bufferViews"][table["properties"][name]["values"]]
            return np.frombuffer(binary[v["byteOffset"] : v["byteOffset"] + v["byteLength"]], dtype="<f8")

        regions, errors = values("region").reshape(-1, 6), values("geometricError")
        assert len(regions) == len(errors) == table["count"]
        row, offset, here = 0, 0, set()
        for level in range(n):
            side = 1 << level
            for m in range(side * side):
                i = offset + m
                assert not content[i] or avail[i]
                if not avail[i]:
                    continue
                xl, yl = demorton(m)
                z, x, y = z0 + level, (x0 << level) + xl, (y0 << level) + yl
                assert z < levels
                if level:
                    assert (z - 1, x // 2, y // 2) in here, "an available tile's parent is available"
                here.add((z, x, y))
                tiles[(z, x, y)] = (regions[row], errors[row], content[i])
                row += 1
            offset += side * side
        for m, on in enumerate(child):
            if on:
                xl, yl = demorton(m)
                z, x, y = z0 + n, (x0 << n) + xl, (y0 << n) + yl
                assert z < levels and (z - 1, x // 2, y // 2) in here
                queue.append((z, x, y))
    return ts, tiles


def geographic_bounds(z, x, y):
    """West, south, east, north (radians) of a tile of the geographic quadtree."""
    w, s = 2 * math.pi / 2**z, math.pi / 2**z
    return -math.pi + x * w, -math.pi / 2 + y * s, -math.pi + (x + 1) * w, -math.pi / 2 + (y + 1) * s


def test_implicit_tileset(server, tmp_path):
    """The default tileset is implicit: small and constant. Its subtrees make tiles
    available where the data is, each tile's region holding its geographic square and its
    children's; its content holds every tree of the explicit (XYZ) tileset's leaves once at
    the leaves, thinned the same way, and the levels above nest like the explicit ones."""
    status, headers, body = server.get("/tileset.json")
    assert status == 200 and len(body) < 10_000
    ts, tiles = walk_implicit(server, "/")
    assert json.loads(server.get("/datasets/demo/tileset.json")[2]) == ts
    leaf = ts["root"]["implicitTiling"]["availableLevels"] - 1
    for (z, x, y), (r, e, content) in tiles.items():
        w, s_, ea, n = geographic_bounds(z, x, y)
        assert r[0] <= w and r[1] <= s_ and r[2] >= ea and r[3] >= n, ((z, x, y), r)
        assert content == (leaf - 2 <= z <= leaf)
        assert e == pytest.approx(0.4 * 2 ** (leaf - z)) if content else e > 1.6
        for c in [(z + 1, 2 * x + dx, 2 * y + dy) for dx in (0, 1) for dy in (0, 1)]:
            if c in tiles:
                cr, ce, _ = tiles[c]
                assert cr[0] >= r[0] - 1e-9 and cr[1] >= r[1] - 1e-9 and cr[2] <= r[2] + 1e-9 and cr[3] <= r[3] + 1e-9, (c, cr, r)
                assert cr[4] >= r[4] - 0.01 and cr[5] <= r[5] + 0.01 and ce < e
    # The content: valid glbs, points inside their tile's region.
    contents = sorted(t for t, v in tiles.items() if v[2])
    files = []
    for i, (z, x, y) in enumerate(contents):
        status, h, glb = server.get(f"/content/{z}/{x}/{y}.glb")
        assert status == 200 and h["content-type"] == "model/gltf-binary", (z, x, y)
        f = tmp_path / f"implicit-{i}.glb"
        f.write_bytes(glb)
        files.append(f)
    assert server.get("/datasets/demo/content/%d/%d/%d.glb" % contents[-1])[2] == files[-1].read_bytes()
    decoded = {}
    for t, f in zip(contents, validate_content(files)):
        decoded[t] = content_trees(f, tiles[t][0], t)
    # Each tree in one leaf, and the same trees with the same points as the XYZ leaves.
    implicit_trees = {}
    for t in contents:
        if t[0] == leaf:
            assert not set(decoded[t]) & set(implicit_trees), "a tree in two leaves"
            implicit_trees.update(decoded[t])
    explicit = json.loads(server.get("/tileset.json?tiling=explicit")[2])
    xyz_trees = {}
    for leaf_node in walk(explicit["root"]):
        [plain] = decode_glbs([write(tmp_path / "x.glb", server.get("/" + leaf_node["content"]["uri"])[2])])
        xyz_trees.update(content_trees(plain))
    assert set(implicit_trees) == set(xyz_trees) and len(xyz_trees) >= 10
    for i, pts in implicit_trees.items():
        assert len(pts) == len(xyz_trees[i]) and near(pts, xyz_trees[i], 0.021), i
    # Levels above the leaves: the trees of the tiles below, fewer points, the same ones.
    for (z, x, y) in contents:
        if z == leaf:
            continue
        below = {}
        for c in [(z + 1, 2 * x + dx, 2 * y + dy) for dx in (0, 1) for dy in (0, 1)]:
            below.update(decoded.get(c, {}))
        assert set(decoded[(z, x, y)]) == set(below), (z, x, y)
        for i, pts in decoded[(z, x, y)].items():
            assert len(pts) < len(below[i]) and near(pts, below[i], 0.021), i
    # Errors: a subtree off the subtree levels or outside the data, a wrong extension,
    # content above the levels of detail.
    assert json.loads(server.get("/subtrees/1/0/0.subtree")[2])["error"] == "zoom_out_of_range"
    assert json.loads(server.get("/subtrees/4/0/0.subtree")[2])["error"] == "outside_data"
    assert json.loads(server.get("/subtrees/0/0/0.glb")[2])["error"] == "unknown_format"
    assert json.loads(server.get("/content/15/0/0.glb")[2])["error"] == "zoom_out_of_range"
    assert json.loads(server.get("/tileset.json?tiling=octree")[2])["error"] == "invalid_query"


def content_trees(plain, region=None, label=None):
    """{tree id: ECEF points} of a decoded content glb, checking its feature ids and, given
    a region (radians, metres), that every point lies inside it."""
    doc, binary = parse_glb(plain.read_bytes())
    if "meshes" not in doc:
        return {}
    ecef, _ = glb_points(doc, binary)
    if region is not None:
        w, s, e, n, lo, hi = region
        lon, lat, h = ecef_to_ll.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
        lon, lat = np.radians(lon), np.radians(lat)
        assert lon.min() >= w and lon.max() <= e and lat.min() >= s and lat.max() <= n, label
        assert h.min() >= lo - 0.01 and h.max() <= hi + 0.01, (label, h.min(), h.max(), lo, hi)
    fid, ids, count, cols = metadata(doc, binary)
    assert fid["featureCount"] == count
    assert sorted(np.unique(ids).astype(int).tolist()) == list(range(count))
    tree_of = cols["id"][:count][ids.astype(int)]
    return {int(t): ecef[tree_of == t] for t in cols["id"][:count]}


def write(path, data):
    path.write_bytes(data)
    return path


def test_tileset(server, demo_region, tmp_path):
    status, headers, body = server.get("/tileset.json?tiling=explicit")
    assert status == 200 and headers["content-type"] == "application/json"
    ts = json.loads(body)
    assert ts["geometricError"] > ts["root"]["geometricError"]
    assert ts["root"]["refine"] == "REPLACE"
    assert "transform" not in ts["root"]
    status, _, named = server.get("/datasets/demo/tileset.json?tiling=explicit")
    assert status == 200 and json.loads(named) == ts
    # Every content URI resolves (relative to the tileset, both routes) to a valid glb whose
    # points lie inside the leaf's region; each tree appears in one leaf only.
    leaves, seen = check_tileset(server, "/", tmp_path)
    assert len(leaves) >= 4
    for leaf in leaves:
        assert re.fullmatch(r"trees/\d+/\d+/\d+\.glb", leaf["content"]["uri"])
    uri = leaves[0]["content"]["uri"]
    assert server.get("/datasets/demo/" + uri)[2] == server.get("/" + uri)[2]
    # CesiumJS copies the tileset URL's query onto the content URLs: accepted, ignored.
    status, _, body = server.get("/" + uri + "?tiling=explicit&v=1")
    assert status == 200 and body == server.get("/" + uri)[2]
    # Every isolated ground-truth tree well inside the region is somewhere in the tileset.
    _, trees = demo_region
    total = sum(1 for t in trees if t["layout"] == "isolated")
    assert len(seen) >= 0.8 * total, (len(seen), total)


def ogrinfo(path):
    out = subprocess.run(["ogrinfo", "-ro", "-al", "-so", str(path)], check=True, capture_output=True, text=True, timeout=60)
    return out.stdout


def test_geojson_inventory(server, demo_tile, tmp_path):
    z, x, y = demo_tile
    status, headers, body = server.get(f"/trees/{z}/{x}/{y}.json")
    assert status == 200, body[:300]
    assert headers["content-type"] == "application/geo+json"
    trees = int(headers["x-treeon-trees"])
    f = tmp_path / "tile.geojson"
    f.write_bytes(body)
    info = ogrinfo(f)
    assert "Geometry: 3D Point" in info, info
    assert int(re.search(r"Feature Count: (\d+)", info).group(1)) == trees >= 1
    assert "WGS 84" in info
    for field in ["id", "height_m", "crown_diameter_m", "isolated", "confidence"]:
        assert re.search(r"^%s: " % field, info, re.M), info

    fc = json.loads(body)
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == trees
    w, s, e, n = tile_bounds_merc(z, x, y)
    (lw, ls), (le, ln) = merc_to_ll.transform(w, s), merc_to_ll.transform(e, n)
    las = laspy.read(io.BytesIO(server.get(f"/trees/{z}/{x}/{y}.las")[2]))
    las_ids = set(np.unique(np.asarray(las.tree_id)).tolist())
    for feat in fc["features"]:
        lon, lat, h = feat["geometry"]["coordinates"]
        assert lw <= lon < le and ls < lat <= ln, (lon, lat)
        assert round(lon, 7) == lon and round(lat, 7) == lat
        p = feat["properties"]
        assert feat["id"] == p["id"] and p["id"] in las_ids
        assert p["height_m"] > 2 and p["crown_diameter_m"] > 0 and 0 <= p["confidence"] <= 1
        assert p["isolated"] is True
        # The apex height: the highest point of the tree's LAS cloud is close to it.
        top = np.asarray(las.z)[np.asarray(las.tree_id) == p["id"]].max()
        assert abs(top - h) < 1.5, (top, h)
    assert {f["id"] for f in fc["features"]} == las_ids

    # Crown polygons: valid, counter-clockwise exteriors, holding their apex.
    status, _, crown_body = server.get(f"/trees/{z}/{x}/{y}.json?geometry=crown")
    assert status == 200
    g = tmp_path / "crowns.geojson"
    g.write_bytes(crown_body)
    assert "Geometry: Polygon" in ogrinfo(g)
    crowns = json.loads(crown_body)["features"]
    assert [c["id"] for c in crowns] == [p["id"] for p in fc["features"]]
    for c, apex in zip(crowns, fc["features"]):
        poly = shapely.geometry.shape(c["geometry"])
        assert poly.is_valid, c["id"]
        assert poly.exterior.is_ccw, "RFC 7946: exterior rings are counter-clockwise"
        assert all(not i.is_ccw for i in poly.interiors)
        pt = shapely.geometry.Point(apex["geometry"]["coordinates"][:2])
        assert poly.buffer(2e-5).contains(pt)
        # The crown's area matches its diameter (a circle of that diameter, within a factor 2).
        geod = pyproj.Geod(ellps="WGS84")
        area = abs(geod.geometry_area_perimeter(poly)[0])
        d = c["properties"]["crown_diameter_m"]
        assert 0.5 * math.pi * d * d / 4 < area < 2 * math.pi * d * d / 4, (area, d)


@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_las_in_ecef_and_web_mercator(server, demo_tile, fmt):
    z, x, y = demo_tile
    base = laspy.read(io.BytesIO(server.get(f"/trees/{z}/{x}/{y}.{fmt}")[2]))
    bx, by, bz = np.asarray(base.x), np.asarray(base.y), np.asarray(base.z)

    status, headers, body = server.get(f"/trees/{z}/{x}/{y}.{fmt}?crs=4978")
    assert status == 200, body[:300]
    las = laspy.read(io.BytesIO(body))
    assert las.header.parse_crs().to_epsg() == 4978
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    r = np.linalg.norm(xyz, axis=1)
    assert len(r) == len(bx) > 1000
    assert r.min() > 6.36e6 and r.max() < 6.37e6, (r.min(), r.max())
    assert np.abs(xyz - to_ecef_like_treeon(bx, by, bz)).max() < 0.005
    assert np.array_equal(np.asarray(las.tree_id), np.asarray(base.tree_id))

    status, headers, body = server.get(f"/trees/{z}/{x}/{y}.{fmt}?crs=3857")
    assert status == 200
    las = laspy.read(io.BytesIO(body))
    assert las.header.parse_crs().to_epsg() == 3857
    mx, my = ds_to_merc.transform(bx, by)
    assert np.abs(np.asarray(las.x) - mx).max() < 0.005 and np.abs(np.asarray(las.y) - my).max() < 0.005
    assert np.abs(np.asarray(las.z) - bz).max() < 0.002
    w, s, e, n = tile_bounds_merc(z, x, y)
    assert w - 30 < np.asarray(las.x).min() and np.asarray(las.x).max() < e + 30

    status, _, body = server.get(f"/trees/{z}/{x}/{y}.{fmt}?crs=dataset")
    assert status == 200 and laspy.read(io.BytesIO(body)).header.parse_crs().to_epsg() == DEMO_EPSG


@pytest.mark.parametrize(
    "query",
    [
        "/trees/18/143137/90501.las?crs=4326",
        "/trees/18/143137/90501.las?crs=4978&crs=3857",
        "/trees/18/143137/90501.glb?crs=4978",
        "/trees/18/143137/90501.json?crs=3857",
        "/trees/18/143137/90501.las?geometry=crown",
        "/trees/18/143137/90501.json?geometry=circle",
        "/trees/18/143137/90501.json?zoom=3",
        "/datasets/demo/trees/18/143137/90501.laz?crs=",
    ],
)
def test_bad_query_parameters(server, query):
    status, headers, body = server.get(query)
    assert status == 400, body
    assert headers["content-type"].startswith("application/json")
    err = json.loads(body)
    assert err["error"] == "invalid_query" and err["message"]


def test_datasets_lists_formats_and_tileset(server):
    _, body = server.get_json("/datasets")
    [ds] = body["datasets"]
    assert ds["formats"] == ["las", "laz", "glb", "json"]
    assert ds["tileset"] == "/datasets/demo/tileset.json"
    assert ds["min_zoom"] <= ds["tileset_zoom"] <= ds["max_zoom"]


def test_openapi_describes_every_route(server):
    status, headers, body = server.get("/openapi.json")
    assert status == 200 and headers["content-type"].startswith("application/json")
    doc = json.loads(body)
    assert doc["openapi"].startswith("3.")
    paths = doc["paths"]
    for p in ["/trees/{z}/{x}/{y}.{format}", "/datasets/{name}/trees/{z}/{x}/{y}.{format}", "/tileset.json",
              "/datasets/{name}/tileset.json", "/datasets", "/healthz", "/readyz", "/metrics", "/openapi.json"]:
        assert p in paths, p
    fmt = [q for q in paths["/trees/{z}/{x}/{y}.{format}"]["get"]["parameters"] if q["name"] == "format"][0]
    assert fmt["schema"]["enum"] == ["las", "laz", "glb", "json"]
    # Every documented path answers from its handler, not the router's fallback.
    for p in paths:
        uri = p.replace("{name}", "demo").replace("{z}", "5").replace("{x}", "17").replace("{y}", "11").replace("{format}", "json")
        status, headers, body = server.get(uri)
        if status != 200:
            assert json.loads(body)["error"] != "not_found", uri


def test_bench_formats_reports_every_format(demo_data, tmp_path):
    import os
    import shutil

    from conftest import BIN

    d = tmp_path / "data"
    shutil.copytree(demo_data, d)
    out = subprocess.run([str(BIN), "bench", "formats", "--data-dir", str(d)], check=True, capture_output=True, text=True,
                         timeout=600, env={**os.environ, "TREEON_LOG": "warn"}).stdout
    m = re.search(r"(\d+) content tiles, (\d+) trees, (\d+) points", out)
    assert m and int(m.group(1)) >= 4 and int(m.group(2)) >= 1, out
    table, levels = out.split("\n\n")[1:3]
    rows = {r.split("|")[1].strip(): r.split("|")[2:6] for r in table.splitlines() if r.startswith("| ") and "---" not in r}
    served = "glb (as served: the leaves thinned to 0.4 m)"
    for fmt in ["las", "laz", "las?crs=4978", "laz?crs=4978", "glb (every point)", served, "json", "json?geometry=crown"]:
        assert fmt in rows, out
        assert float(rows[fmt][1]) > 0, (fmt, rows[fmt])
    per_tree = {k: float(v[1]) for k, v in rows.items() if k != "format"}
    # The compressed and quantized formats are smaller than plain LAS; the served glb
    # (thinned) smaller than every point's.
    assert per_tree["laz"] < per_tree["las"] and per_tree["glb (every point)"] < per_tree["las"]
    assert per_tree[served] < per_tree["glb (every point)"]
    # The levels: every tree at every level, fewer points and bytes per level up.
    lv = [[c.strip() for c in r.split("|")[1:-1]] for r in levels.splitlines()[2:]]
    assert [int(r[0]) for r in lv] == [18, 17, 16] and [float(r[1]) for r in lv] == [0.4, 0.8, 1.6]
    assert len({r[3] for r in lv}) == 1 and int(lv[0][3]) == int(m.group(2))
    points, size = [float(r[4]) for r in lv], [float(r[5]) for r in lv]
    assert points[0] > points[1] > points[2] > 0 and size[0] > size[1] > size[2] > 0
    assert size[0] == per_tree[served]


def check_tileset(server, prefix, tmp_path):
    """Fetches {prefix}tileset.json, checks its rules, validates and decodes every content
    tile (points inside the tile's region, each tree in one leaf; a tile above the leaves
    holds the trees of the leaves under it, each a subset of its points there, fewer per
    level up); returns (leaves, trees)."""
    status, headers, body = server.get(prefix + "tileset.json?tiling=explicit")
    assert status == 200 and headers["content-type"] == "application/json"
    ts = json.loads(body)
    assert ts["asset"]["version"] == "1.1"
    contents = []
    leaves = walk(ts["root"], contents=contents)
    seen, files, decoded = set(), [], {}
    uris = [node["content"]["uri"] for node in contents]
    for i, uri in enumerate(uris):
        path = urllib.parse.urljoin(prefix + "tileset.json?tiling=explicit", uri)
        status, headers, glb = server.get(path)
        assert status == 200 and headers["content-type"] == "model/gltf-binary", path
        assert int(headers["x-treeon-trees"]) >= 0
        f = tmp_path / ("content-%d.glb" % i)
        f.write_bytes(glb)
        files.append(f)
    plain = validate_content(files)
    for node, uri, f in zip(contents, uris, plain):
        decoded[uri] = content_trees(f, node["boundingVolume"]["region"], uri)
        if node in leaves:
            tree_ids = set(decoded[uri])
            assert not tree_ids & seen, "a tree in two leaves"
            seen |= tree_ids
    # Levels of detail: a tile's trees are its leaves' (every one with a point at the
    # level), each a subset of the tree's points one level down, with fewer points.
    levels = 0
    for node in contents:
        kids = [c for c in node.get("children", []) if "content" in c]
        if not kids:
            continue
        levels += 1
        below = {}
        for c in kids:
            below.update(decoded[c["content"]["uri"]])
        here = decoded[node["content"]["uri"]]
        assert set(here) <= set(below) and len(here) >= 0.5 * len(below), node["content"]["uri"]
        for t, pts in here.items():
            # Each tile snaps positions to its own 1 cm grid.
            assert len(pts) < len(below[t]) and near(pts, below[t], 0.021), t
    assert levels >= 1, "no level of detail above the leaves"
    return leaves, seen


def test_real_chm_dataset_in_every_format(tmp_path):
    """Kootenay (British Columbia, EPSG:32611, CHM only): the tileset, glb, GeoJSON and ECEF
    LAS of a real survey in another CRS and hemisphere of longitudes."""
    from conftest import start_server
    from test_config import kootenay_config

    cfg = kootenay_config(tmp_path, "tileset_zoom = 19")
    s = start_server(tmp_path / "d", args=["--config", str(cfg)])
    try:
        leaves, trees = check_tileset(s, "/datasets/kootenay/", tmp_path)
        assert all(re.fullmatch(r"trees/19/\d+/\d+\.glb", l["content"]["uri"]) for l in leaves)
        assert len(trees) >= 20, len(trees)
        # Longitudes west of Greenwich: about -117°.
        r = leaves[0]["boundingVolume"]["region"]
        assert -118 < math.degrees(r[0]) < -116 and 48 < math.degrees(r[1]) < 51, r
        # CHM heights: the regions start near 0 (ground) minus the vertical margin.
        assert all(-6.01 <= l["boundingVolume"]["region"][4] <= 0 for l in leaves)
        # The inventory of the leaves holds the same trees as their glb content.
        inventory = set()
        for l in leaves:
            status, headers, body = s.get("/datasets/kootenay/" + l["content"]["uri"].replace(".glb", ".json"))
            assert status == 200 and headers["content-type"] == "application/geo+json"
            for f in json.loads(body)["features"]:
                lon, lat = f["geometry"]["coordinates"][:2]
                assert -118 < lon < -116 and 48 < lat < 51
                inventory.add(f["id"])
        assert inventory == trees
        # ECEF LAS of one leaf: near the earth's radius, in EPSG:4978.
        uri = next(l["content"]["uri"] for l in leaves)
        status, _, body = s.get("/datasets/kootenay/" + uri.replace(".glb", ".laz") + "?crs=4978")
        assert status == 200
        las = laspy.read(io.BytesIO(body))
        if len(las.points):
            assert las.header.parse_crs().to_epsg() == 4978
            r = np.linalg.norm(np.stack([las.x, las.y, las.z], axis=1), axis=1)
            assert 6.35e6 < r.min() and r.max() < 6.37e6
    finally:
        assert s.stop() == 0


def test_metrics_count_glb_and_json_tiles(server, demo_tile):
    z, x, y = demo_tile
    for fmt in ["glb", "json"]:
        assert server.get(f"/trees/{z}/{x}/{y}.{fmt}")[0] == 200
    text = server.get("/metrics")[2].decode()
    values = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, v = line.rpartition(" ")
            values[key] = float(v)
    for fmt in ["glb", "json"]:
        assert values['treeon_tiles_computed_total{dataset="demo",format="%s"}' % fmt] >= 1
