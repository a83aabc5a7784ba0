"""End to end: the tile cache (hits, persistence, purge, PostgreSQL + object store) and the
HTTP behaviours around it (ETag/304, Cache-Control, CORS, compression), and load control
(503 + Retry-After past the queue, 504 past the timeout)."""

import gzip
import json
import re
import shutil
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pyproj
import pytest

from conftest import BIN, ROOT, start_server
from test_tiles import DEMO_EPSG, isolated_tile, tile_of, to_merc

TOKEN = "e2e-admin-token-0123456789"
TO_LONLAT = pyproj.Transformer.from_crs(3857, 4326, always_xy=True)


def metrics(server):
    status, _, body = server.get("/metrics")
    assert status == 200
    values = {}
    for line in body.decode().splitlines():
        if line and not line.startswith("#"):
            key, _, v = line.rpartition(" ")
            values[key] = float(v)
    return values


def cache_count(values, fmt, result):
    return values.get('treeon_cache_requests_total{format="%s",result="%s"}' % (fmt, result), 0)


def computed(values, fmt):
    return values.get('treeon_tiles_computed_total{dataset="demo",format="%s"}' % fmt, 0)


def tree_tiles(trees, z=18, n=8):
    """Up to n distinct tiles at zoom z that hold an isolated ground-truth tree."""
    tiles = []
    for t in sorted(trees, key=lambda t: -t["height_m"]):
        tile = tile_of(*to_merc.transform(t["x"], t["y"]), z)
        if t["layout"] == "isolated" and tile not in tiles:
            tiles.append(tile)
    return tiles[:n]


def lonlat_box(z, x, y, inset=1e-7):
    """The tile's WGS84 box, pulled in a little so that it overlaps no neighbour."""
    half = 20037508.342789244
    size = 2 * half / 2**z
    w, n = -half + x * size, half - y * size
    lon0, lat0 = TO_LONLAT.transform(w, n - size)
    lon1, lat1 = TO_LONLAT.transform(w + size, n)
    return [lon0 + inset, lat0 + inset, lon1 - inset, lat1 - inset]


def request(server, path, method="GET", headers=None, data=None):
    req = urllib.request.Request(server.url + path, method=method, headers=headers or {}, data=data)
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def purge(server, body, token=TOKEN):
    headers = {"content-type": "application/json"}
    if token is not None:
        headers["authorization"] = "Bearer " + token
    status, headers, raw = request(server, "/admin/purge", "POST", headers, json.dumps(body).encode())
    return status, headers, json.loads(raw)


@pytest.fixture
def fresh(demo_data, tmp_path):
    """A data dir of its own (the demo region, an empty cache) and a server factory."""
    d = tmp_path / "data"
    shutil.copytree(demo_data, d)
    shutil.rmtree(d / "cache", ignore_errors=True)
    servers = []

    def start(*args, **kw):
        s = start_server(d, args=list(args), **kw)
        servers.append(s)
        return s

    yield d, start
    for s in servers:
        assert s.stop() == 0, s.log()


def test_second_request_is_a_byte_identical_cache_hit(fresh, demo_region):
    _, start = fresh
    s = start()
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    for fmt in ["las", "glb", "json"]:
        path = f"/trees/{z}/{x}/{y}.{fmt}"
        st1, h1, b1 = s.get(path)
        st2, h2, b2 = s.get(path)
        assert (st1, st2) == (200, 200)
        assert (h1["x-treeon-cache"], h2["x-treeon-cache"]) == ("miss", "hit")
        assert b1 == b2 and len(b1) > 0
        assert h1["etag"] == h2["etag"] and h1["x-treeon-trees"] == h2["x-treeon-trees"]
        v = metrics(s)
        assert cache_count(v, fmt, "miss") == 1 and cache_count(v, fmt, "hit") == 1
        assert computed(v, fmt) == 1, "the hit computed nothing"
    # A query variant is its own entry.
    _, h, b = s.get(f"/trees/{z}/{x}/{y}.las?crs=4978")
    assert h["x-treeon-cache"] == "miss" and b != s.get(f"/trees/{z}/{x}/{y}.las")[2]
    v = metrics(s)
    assert v['treeon_cache_bytes_total{direction="read"}'] > 0
    assert v['treeon_cache_bytes_total{direction="written"}'] > 0
    # The files are where the docs say.
    assert (s.data_dir / "cache" / "index.sqlite").exists()
    assert len(list((s.data_dir / "cache" / "tiles").glob("*/*.las"))) == 2


def test_concurrent_cold_requests_compute_once(fresh, demo_region):
    _, start = fresh
    s = start()
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    bodies, barrier = [], threading.Barrier(8)

    def get():
        barrier.wait()
        bodies.append(s.get(f"/trees/{z}/{x}/{y}.glb"))

    threads = [threading.Thread(target=get) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [b[0] for b in bodies] == [200] * 8
    assert len({b[2] for b in bodies}) == 1
    v = metrics(s)
    assert computed(v, "glb") == 1
    assert cache_count(v, "glb", "miss") == 1
    assert cache_count(v, "glb", "joined") + cache_count(v, "glb", "hit") == 7


def test_etag_304_and_cache_control(server, demo_region):
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    for path in [f"/trees/{z}/{x}/{y}.laz", "/tileset.json"]:
        status, h, body = server.get(path)
        assert status == 200
        etag = h["etag"]
        assert etag.startswith('"') and etag.endswith('"') and len(etag) == 34, etag  # strong
        assert h["cache-control"] == "public, max-age=3600"
        status, h2, body2 = server.get(path, headers={"If-None-Match": etag})
        assert status == 304 and body2 == b""
        assert h2["etag"] == etag and h2["cache-control"] == "public, max-age=3600"
        # Weak comparison, lists, and `*`.
        for inm in ["W/" + etag, '"nope", ' + etag, "*"]:
            assert server.get(path, headers={"If-None-Match": inm})[0] == 304, inm
        status, _, body3 = server.get(path, headers={"If-None-Match": '"0000"'})
        assert status == 200 and body3 == body
    # Errors are never cached.
    status, h, _ = server.get("/trees/abc/1/1.las")
    assert status == 400 and h["cache-control"] == "no-store"


def test_cors_default_any_origin(server):
    _, h, _ = server.get("/datasets", headers={"Origin": "https://map.example"})
    assert h["access-control-allow-origin"] == "*"
    assert "etag" in h["access-control-expose-headers"].lower()
    status, h, _ = request(
        server,
        "/trees/18/143137/90501.glb",
        "OPTIONS",
        {"Origin": "https://map.example", "Access-Control-Request-Method": "GET"},
    )
    assert status == 200
    assert h["access-control-allow-origin"] == "*"
    assert "GET" in h["access-control-allow-methods"]


def test_cors_configured_origins_and_off(fresh):
    _, start = fresh
    s = start("--cors-origins", "https://a.example,https://b.example")
    _, h, _ = s.get("/datasets", headers={"Origin": "https://b.example"})
    assert h["access-control-allow-origin"] == "https://b.example"
    _, h, _ = s.get("/datasets", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in {k.lower() for k in h}
    s.stop()
    s = start("--cors-origins", "none")
    _, h, _ = s.get("/datasets", headers={"Origin": "https://a.example"})
    assert "access-control-allow-origin" not in {k.lower() for k in h}


def test_compression_where_it_helps(server, demo_region):
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    for fmt in ["las", "glb", "json"]:
        path = f"/trees/{z}/{x}/{y}.{fmt}"
        _, h, plain = server.get(path)
        assert "content-encoding" not in {k.lower() for k in h}, "identity unless asked"
        status, hz, packed = server.get(path, headers={"Accept-Encoding": "gzip"})
        assert status == 200 and hz["content-encoding"] == "gzip", fmt
        assert gzip.decompress(packed) == plain
        assert len(packed) < len(plain), fmt
        assert hz["etag"] == h["etag"][:-1] + '-gzip"', "its own strong tag"
        assert "accept-encoding" in hz["vary"].lower()
        # Revalidating the compressed copy: 304 with the tag the client holds.
        status, h304, _ = server.get(path, headers={"Accept-Encoding": "gzip", "If-None-Match": hz["etag"]})
        assert status == 304 and h304["etag"] == hz["etag"]
        _, hb, _ = server.get(path, headers={"Accept-Encoding": "br"})
        assert hb["content-encoding"] == "br"
    # LAZ is compressed already: sent as is.
    _, h, _ = server.get(f"/trees/{z}/{x}/{y}.laz", headers={"Accept-Encoding": "gzip, br"})
    assert "content-encoding" not in {k.lower() for k in h}


def test_overload_answers_503_with_retry_after(fresh, demo_region):
    _, start = fresh
    s = start("--max-concurrent-tiles", "1", "--max-queued-tiles", "0")
    _, trees = demo_region
    tiles = tree_tiles(trees, n=6)
    assert len(tiles) >= 4
    results, barrier = [], threading.Barrier(len(tiles))

    def get(tile):
        barrier.wait()
        results.append(s.get("/trees/%d/%d/%d.glb" % tile))

    threads = [threading.Thread(target=get, args=(t,)) for t in tiles]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    statuses = sorted(r[0] for r in results)
    assert 200 in statuses and 503 in statuses, statuses
    for status, h, body in results:
        if status == 503:
            err = json.loads(body)
            assert err["error"] == "overloaded" and err["message"]
            assert int(h["retry-after"]) >= 1
            assert h["cache-control"] == "no-store"
    v = metrics(s)
    assert v['treeon_rejected_total{reason="queue_full"}'] == statuses.count(503)
    assert v["treeon_tiles_in_flight"] == 0 and v["treeon_tiles_queued"] == 0
    # Once idle, a refused tile computes.
    assert s.get("/trees/%d/%d/%d.glb" % tiles[-1])[0] == 200


def test_timeout_answers_504_and_the_tile_still_lands(fresh, demo_region):
    _, start = fresh
    s = start("--request-timeout", "0.05")
    _, trees = demo_region
    # A z15 tile holds the whole demo region: far more than 50 ms to compute.
    tree = trees[0]
    z, x, y = tile_of(*to_merc.transform(tree["x"], tree["y"]), 15)
    path = f"/trees/{z}/{x}/{y}.glb"
    t0 = time.time()
    status, h, body = s.get(path)
    assert status == 504, (status, body[:200])
    assert json.loads(body)["error"] == "timeout"
    assert time.time() - t0 < 10
    # The computation went on in its own task and was cached.
    for _ in range(600):
        time.sleep(0.5)
        status, h, _ = s.get(path)
        if status == 200:
            break
    assert status == 200 and h["x-treeon-cache"] in ("hit", "joined")
    assert metrics(s)['treeon_rejected_total{reason="timeout"}'] >= 1


def test_request_size_limits(server):
    status, _, body = server.get("/trees/18/143137/90501.las?crs=" + "x" * 300)
    assert status == 414 and json.loads(body)["error"] == "uri_too_long"
    status, _, body = server.get("/" + "a" * 3000)
    assert status == 414


def test_admin_without_token_is_disabled(server):
    status, _, body = purge(server, {"all": True})
    assert status == 403 and body["error"] == "admin_disabled"


def test_purge_removes_exactly_what_it_should(fresh, demo_region):
    d, start = fresh
    s = start("--admin-token", TOKEN)
    _, trees = demo_region
    a, b = tree_tiles(trees, n=2)
    child = (19, a[1] * 2, a[2] * 2)
    paths = {
        "a": "/trees/%d/%d/%d.las" % a,
        "a_glb": "/trees/%d/%d/%d.glb" % a,
        "b": "/trees/%d/%d/%d.las" % b,
        "child": "/trees/%d/%d/%d.las" % child,
    }
    for p in paths.values():
        assert s.get(p)[1]["x-treeon-cache"] == "miss"

    def cached():
        return {k: s.get(p)[1]["x-treeon-cache"] == "hit" for k, p in paths.items()}

    # Refusals first: nothing is removed.
    assert purge(s, {"all": True}, token=None)[0] == 401
    status, h, body = purge(s, {"all": True}, token="wrong-token-wrong-token")
    assert status == 401 and body["error"] == "unauthorized" and h["www-authenticate"].startswith("Bearer")
    assert purge(s, {"everything": True})[2]["error"] == "invalid_purge"
    assert purge(s, {})[0] == 400
    status, _, raw = request(
        s,
        "/admin/purge",
        "POST",
        {"authorization": "Bearer " + TOKEN, "content-type": "application/json"},
        b'{"dataset": "' + b"x" * 20000 + b'"}',
    )
    assert status == 413 and json.loads(raw)["error"] == "body_too_large"
    assert all(cached().values())
    # Tile a's box at zoom 18 only: a's two formats (and the level-of-detail entry its glb
    # is made of), not its z19 child, not b.
    status, _, body = purge(s, {"dataset": "demo", "bbox": lonlat_box(*a), "min_zoom": 18, "max_zoom": 18})
    assert status == 200 and body == {"purged": 3}
    assert cached() == {"a": False, "a_glb": False, "b": True, "child": True}
    # Another dataset's name removes nothing of demo's.
    assert purge(s, {"dataset": "other"})[2] == {"purged": 0}
    # The CLI, through the server and directly on the cache.
    out = subprocess.run(
        [str(BIN), "purge", "--server", s.url, "--admin-token", TOKEN, "--bbox", ",".join(map(str, lonlat_box(*b))), "--zoom", "18"],
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "purged 1 " in out.stdout, out.stdout
    assert cached() == {"a": True, "a_glb": True, "b": False, "child": True}  # cached() refilled a and b
    out = subprocess.run([str(BIN), "purge", "--data-dir", str(d), "--dataset", "demo"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "purged 5 " in out.stdout, out.stdout  # four tiles and a_glb's lod entry
    assert not any(cached().values())
    status, _, body = purge(s, {"all": True})
    assert body == {"purged": 5}
    v = metrics(s)
    assert v['treeon_cache_purged_total{origin="http"}'] == 3 + 1 + 5


def geographic_tile(lon, lat, z):
    """The implicit tileset's tile (geographic quadtree, y from the south) holding a point."""
    n = 2**z
    return z, int((lon + 180) / 360 * n), int((lat + 90) / 180 * n)


def test_purge_reaches_the_implicit_tilesets_tiles(fresh, demo_region):
    """A bbox purge also removes the implicit tileset's content and subtrees (numbered in the
    geographic quadtree) over the box and over the leaves purged with it — their content
    is cut from those leaves — and nothing of either numbering elsewhere."""
    _, start = fresh
    s = start("--admin-token", TOKEN)
    _, trees = demo_region
    to_lonlat = pyproj.Transformer.from_crs(DEMO_EPSG, 4326, always_xy=True)
    iso = [t for t in sorted(trees, key=lambda t: -t["height_m"]) if t["layout"] == "isolated"]
    a = iso[0]
    b = max(iso, key=lambda t: (t["x"] - a["x"]) ** 2 + (t["y"] - a["y"]) ** 2)
    # Far enough that no purged reach (a z18 leaf, the z17 tiles over it: ~280 m) gets to b.
    assert (b["x"] - a["x"]) ** 2 + (b["y"] - a["y"]) ** 2 > 350**2

    def paths(t):
        lon, lat = to_lonlat.transform(t["x"], t["y"])
        xyz = tile_of(*to_merc.transform(t["x"], t["y"]), 18)
        return {
            "content18": "/content/%d/%d/%d.glb" % geographic_tile(lon, lat, 18),
            "content17": "/content/%d/%d/%d.glb" % geographic_tile(lon, lat, 17),
            "subtree18": "/subtrees/%d/%d/%d.subtree" % geographic_tile(lon, lat, 18),
            "xyz18": "/trees/%d/%d/%d.las" % xyz,
        }, (lon, lat)

    pa, (lon, lat) = paths(a)
    pb, _ = paths(b)
    assert not set(pa.values()) & set(pb.values())
    every = {**{"a_" + k: p for k, p in pa.items()}, **{"b_" + k: p for k, p in pb.items()}}
    for p in every.values():
        status, h, _ = s.get(p)
        assert status == 200 and h["x-treeon-cache"] == "miss", (p, status)

    def cached():
        return {k: s.get(p)[1]["x-treeon-cache"] == "hit" for k, p in every.items()}

    assert all(cached().values())
    # A box of a metre or two around tree a, zooms 17..18.
    box = [lon - 1e-5, lat - 1e-5, lon + 1e-5, lat + 1e-5]
    status, _, body = purge(s, {"bbox": box, "min_zoom": 17, "max_zoom": 18})
    assert status == 200 and body["purged"] >= len(pa), body
    after = cached()
    assert after == {k: k.startswith("b_") for k in every}, after


def test_cache_persists_across_restart(fresh, demo_region):
    _, start = fresh
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    s = start()
    _, h, first = s.get(f"/trees/{z}/{x}/{y}.laz")
    assert h["x-treeon-cache"] == "miss"
    assert s.stop() == 0
    s = start()
    _, h, again = s.get(f"/trees/{z}/{x}/{y}.laz")
    assert h["x-treeon-cache"] == "hit" and again == first
    assert computed(metrics(s), "laz") == 0


def test_cache_off_still_serves(fresh, demo_region):
    _, start = fresh
    s = start("--cache-index", "off")
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    _, h1, b1 = s.get(f"/trees/{z}/{x}/{y}.las")
    _, h2, b2 = s.get(f"/trees/{z}/{x}/{y}.las")
    assert (h1["x-treeon-cache"], h2["x-treeon-cache"]) == ("miss", "miss")
    assert b1 == b2 and h1["etag"] == h2["etag"]
    assert purge(s, {"all": True})[0] == 403


def objects_in(where):
    """The .glb objects in a store: files under a folder, or keys in the S3 bucket."""
    if isinstance(where, Path):
        return [p.name for p in where.rglob("*.glb")]
    req = urllib.request.Request(where["AWS_ENDPOINT"] + "/treeon-cache?list-type=2&prefix=tiles/")
    listing = urllib.request.urlopen(req, timeout=30).read().decode()
    return [k for k in re.findall(r"<Key>([^<]+)</Key>", listing) if k.endswith(".glb")]


@pytest.mark.parametrize("store", ["file", "s3"])
def test_postgres_and_object_store_shared_by_two_instances(store, postgres, fresh, demo_region, tmp_path, request):
    """Two servers on one PostgreSQL index and one object store — object_store's
    local-file backend (file://) or its S3 client against an S3-compatible server on
    loopback (s3://) — one computes, the other hits; a purge through either is seen by both;
    the schema is migrated once, by whichever starts first."""
    d, _ = fresh
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    if store == "file":
        env, where = {}, tmp_path / "objects"
        url = where.as_uri()
    else:
        env = where = request.getfixturevalue("s3")
        url = "s3://treeon-cache/tiles"
    psql = ["psql", postgres, "-v", "ON_ERROR_STOP=1", "-tAc"]
    subprocess.run(psql + ["DROP TABLE IF EXISTS tiles, seed_tiles, _sqlx_migrations"], check=True, capture_output=True, timeout=30)
    args = ["--cache-index", postgres, "--cache-store", url, "--admin-token", TOKEN]
    # Both serve the same raster files (the data version fingerprints their paths), as
    # instances behind one load balancer do; data2 only names the second one's log.
    s1 = start_server(d, args=args, env=env)
    s2 = start_server(tmp_path / "data2", args=args + ["--data-dir", str(d)], env=env)
    try:
        path = f"/trees/{z}/{x}/{y}.glb"
        _, h1, b1 = s1.get(path)
        _, h2, b2 = s2.get(path)
        assert (h1["x-treeon-cache"], h2["x-treeon-cache"]) == ("miss", "hit")
        assert b1 == b2 and h1["etag"] == h2["etag"]
        assert computed(metrics(s2), "glb") == 0
        assert len(objects_in(where)) == 1
        assert not (d / "cache" / "index.sqlite").exists(), "no SQLite when PostgreSQL is the index"
        rows = subprocess.run(psql + ["SELECT dataset, z, x, y, format FROM tiles"],
                              capture_output=True, text=True, timeout=30, check=True).stdout.split()
        # The glb and the leaf's level-of-detail entry it is made of.
        assert sorted(rows) == [f"demo|{z}|{x}|{y}|glb", f"demo|{z}|{x}|{y}|lod"]
        migrations = subprocess.run(psql + ["SELECT count(*) FROM _sqlx_migrations"],
                                    capture_output=True, text=True, timeout=30, check=True).stdout.strip()
        assert migrations == str(len(list((ROOT / "migrations" / "postgres").glob("*.sql"))))
        # A bbox purge (tile ranges in SQL) through one instance, seen by the other.
        other = next(t for t in tree_tiles(trees) if t != (z, x, y))
        other_path = "/trees/%d/%d/%d.glb" % other
        assert s2.get(other_path)[1]["x-treeon-cache"] == "miss"
        assert s1.get(other_path)[1]["x-treeon-cache"] == "hit"
        status, _, body = purge(s1, {"bbox": lonlat_box(*other), "min_zoom": 18, "max_zoom": 18})
        assert status == 200 and body == {"purged": 2}  # the glb and its lod entry
        assert len(objects_in(where)) == 1
        assert s2.get(path)[1]["x-treeon-cache"] == "hit"
        status, _, body = purge(s2, {"dataset": "demo"})
        assert status == 200 and body == {"purged": 2}
        assert objects_in(where) == [], "the purged object is gone"
        assert s1.get(path)[1]["x-treeon-cache"] == "miss"
        assert s2.get(path)[1]["x-treeon-cache"] == "hit"
    finally:
        assert s1.stop() == 0, s1.log()
        assert s2.stop() == 0, s2.log()


def unbrotli(data):
    """brotli -d through Debian's `brotli` tool (make deps-test installs it)."""
    exe = shutil.which("brotli")
    assert exe, "brotli not found: apt install brotli (make deps-test does)"
    return subprocess.run([exe, "-d", "-c"], input=data, capture_output=True, check=True, timeout=60).stdout


def test_compressed_variants_made_once_and_byte_identical(fresh, demo_region):
    """gzip and br bodies of a cached tile are compressed once (then served from memory),
    decompress to the identity bytes, carry their own tags and revalidate to 304."""
    _, start = fresh
    s = start()
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    for fmt in ["las", "glb", "json"]:
        path = f"/trees/{z}/{x}/{y}.{fmt}"
        _, h, plain = s.get(path)
        assert h["x-treeon-cache"] == "miss"
        assert "accept-encoding" in h["vary"].lower(), "identity varies too"
        for enc, decode in [("gzip", gzip.decompress), ("br", unbrotli)]:
            bodies = []
            for _ in range(3):
                status, he, packed = s.get(path, headers={"Accept-Encoding": enc})
                assert status == 200 and he["content-encoding"] == enc, (fmt, enc, he)
                assert he["x-treeon-cache"] == "hit"
                assert he["etag"] == h["etag"][:-1] + f'-{enc}"'
                assert "accept-encoding" in he["vary"].lower()
                assert he["content-type"] == h["content-type"]
                assert int(he["content-length"]) == len(packed) < len(plain)
                bodies.append(packed)
            assert bodies[0] == bodies[1] == bodies[2], "the stored variant, not a new one"
            assert decode(bodies[0]) == plain, (fmt, enc)
            st, h304, _ = s.get(path, headers={"Accept-Encoding": enc, "If-None-Match": he["etag"]})
            assert st == 304 and h304["etag"] == he["etag"]
        # A client preferring br by quality gets it; refusing both gets identity.
        _, hq, _ = s.get(path, headers={"Accept-Encoding": "gzip;q=0.5, br;q=0.9"})
        assert hq["content-encoding"] == "br"
        _, hn, body = s.get(path, headers={"Accept-Encoding": "gzip;q=0, br;q=0"})
        assert "content-encoding" not in hn and body == plain
    v = metrics(s)
    for enc in ["gzip", "br"]:
        assert v['treeon_compressed_variants_total{encoding="%s"}' % enc] == 3, "once per tile and format"
    assert v['treeon_hot_cache_requests_total{result="hit"}'] >= 3 * 2 * 3
    assert v["treeon_hot_cache_entries"] == 3
    assert v["treeon_hot_cache_bytes"] > 0


def test_revalidation_reads_no_bytes(fresh, demo_region):
    """A 304 for a cached tile comes from the cache index: with its file deleted (and a new
    process, so nothing is in memory) the tag still revalidates; a plain GET then finds the
    row without its bytes, repairs it and computes the tile again."""
    d, start = fresh
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    path = f"/trees/{z}/{x}/{y}.las"
    s = start()
    _, h, plain = s.get(path)
    _, hz, _ = s.get(path, headers={"Accept-Encoding": "gzip"})
    assert s.stop() == 0
    files = list((d / "cache" / "tiles").glob("*/*.las"))
    assert len(files) == 1
    files[0].unlink()
    s = start()
    for tag, enc in [(h["etag"], None), (hz["etag"], "gzip")]:
        headers = {"If-None-Match": tag}
        if enc:
            headers["Accept-Encoding"] = enc
        status, h304, body = s.get(path, headers=headers)
        assert status == 304 and body == b"" and h304["etag"] == tag
        assert h304["cache-control"] == "public, max-age=3600"
        assert "accept-encoding" in h304["vary"].lower()
    v = metrics(s)
    assert v['treeon_not_modified_total{source="index"}'] == 2
    assert v.get('treeon_cache_bytes_total{direction="read"}', 0) == 0, "no bytes read"
    assert computed(v, "las") == 0
    # Another tag: the bytes are needed, the row is repaired, the tile computed again.
    status, h2, again = s.get(path, headers={"If-None-Match": '"0000"'})
    assert status == 200 and h2["x-treeon-cache"] == "miss" and again == plain
    assert computed(metrics(s), "las") == 1


def test_hot_cache_sees_purges_by_others_and_can_be_off(fresh, demo_region):
    """Held in memory, a tile purged behind the server's back (the CLI on its cache) is not
    served again; with --hot-cache-mb 0 nothing is held and hits read the store."""
    d, start = fresh
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    path = f"/trees/{z}/{x}/{y}.glb"
    s = start()
    _, h, first = s.get(path)
    assert s.get(path)[1]["x-treeon-cache"] == "hit"
    out = subprocess.run([str(BIN), "purge", "--data-dir", str(d), "--all"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "purged 2 " in out.stdout, out.stderr  # the glb, its lod entry
    _, h2, again = s.get(path)
    assert h2["x-treeon-cache"] == "miss" and again == first
    v = metrics(s)
    assert v['treeon_hot_cache_requests_total{result="stale"}'] == 1
    assert s.stop() == 0
    s = start("--hot-cache-mb", "0")
    for _ in range(2):
        _, h3, b3 = s.get(path)
        assert h3["x-treeon-cache"] == "hit" and b3 == first
        _, hz, packed = s.get(path, headers={"Accept-Encoding": "gzip"})
        assert hz["content-encoding"] == "gzip" and gzip.decompress(packed) == first
    v = metrics(s)
    assert v.get("treeon_hot_cache_entries", 0) == 0
    assert v['treeon_cache_bytes_total{direction="read"}'] == 4 * len(first), "every hit read the store"
    assert v['treeon_compressed_variants_total{encoding="gzip"}'] == 2, "nothing kept: compressed per response"
