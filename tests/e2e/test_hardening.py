"""End to end: faults injected into a running treeon (issue 16) — altered cached bytes, a
damaged cache index, idle and slow connections, links out of the viewer folder, odd
headers and paths, a raster too small to hold a tree, GDAL's own messages. Each case is
listed with what the server did in docs/operations.md, "Fault injection"."""

import concurrent.futures
import hashlib
import json
import os
import shutil
import socket
import subprocess
import time
import urllib.request

import pytest

from conftest import BIN, start_server
from test_cache import TOKEN, fresh, metrics, purge, request  # noqa: F401 (fixture)
from test_tiles import isolated_tile


def cached_file(data_dir, ext):
    files = [p for p in (data_dir / "cache" / "tiles").rglob("*." + ext) if not p.name.startswith(".")]
    assert len(files) == 1, files
    return files[0]


@pytest.mark.parametrize("ext,damage", [("glb", "random"), ("las", "flip8")])
def test_altered_cached_bytes_are_recomputed_not_served(fresh, demo_region, ext, damage):
    d, start = fresh
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    s = start()
    status, h, good = s.get(f"/trees/{z}/{x}/{y}.{ext}")
    assert status == 200 and h["x-treeon-cache"] == "miss"
    assert s.stop() == 0
    f = cached_file(d, ext)
    raw = bytearray(f.read_bytes())
    if damage == "random":
        raw = bytearray(os.urandom(len(raw)))
    else:
        for i in range(len(raw) // 2, len(raw) // 2 + 8):
            raw[i] ^= 0xFF
    f.write_bytes(bytes(raw))
    s = start()
    status, h, body = s.get(f"/trees/{z}/{x}/{y}.{ext}")
    assert status == 200
    assert h["x-treeon-cache"] == "miss", "altered bytes served as a hit"
    assert body == good
    assert h["etag"].strip('"') == hashlib.sha256(body).hexdigest()[:32]
    assert metrics(s)['treeon_cache_errors_total{op="verify"}'] == 1
    assert "do not match their digest" in s.log()
    # Repaired: the next answer is a hit of the right bytes.
    status, h, again = s.get(f"/trees/{z}/{x}/{y}.{ext}")
    assert h["x-treeon-cache"] == "hit" and again == good


def test_a_damaged_cache_index_is_reported_and_tiles_still_served(fresh, demo_region):
    d, start = fresh
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    s = start()
    assert s.get(f"/trees/{z}/{x}/{y}.json")[0] == 200
    assert s.stop() == 0
    index = d / "cache" / "index.sqlite"
    size = index.stat().st_size
    assert size >= 8192, size
    with open(index, "r+b") as f:
        f.seek(4096)
        f.write(os.urandom(4096))
    s = start()
    status, body = s.get_json("/readyz")
    assert status == 200 and body["status"] == "degraded", body
    [check] = [c for c in body["checks"] if c["check"] == "cache_index"]
    assert not check["ok"] and "damaged" in check["error"], check
    assert metrics(s)["treeon_cache_degraded"] == 1
    status, _, _ = s.get(f"/trees/{z}/{x}/{y}.json")
    assert status == 200
    assert "the tile cache is off" in s.log()
    # Said once, at start — not once per request.
    assert [line for line in s.log().splitlines() if "malformed" in line] == [
        line for line in s.log().splitlines() if "the tile cache is off" in line
    ]


def test_idle_and_slow_connections_are_closed_and_healthz_answers(fresh):
    _, start = fresh
    s = start("--header-timeout", "1", "--max-connections", "32")
    host, port = s.url.removeprefix("http://").split(":")
    idle = [socket.create_connection((host, int(port))) for _ in range(96)]
    slow = socket.create_connection((host, int(port)))
    slow.sendall(b"GET /healthz HTTP/1.1\r\nHo")
    began = time.time()
    # 96 idle connections against a limit of 32: /healthz waits for a slot, not forever.
    with urllib.request.urlopen(s.url + "/healthz", timeout=15) as r:
        assert r.status == 200
    assert time.time() - began < 20
    # Every idle one is closed by the server once its header time is up.
    for c in idle[:32] + [slow]:
        c.settimeout(5)
        try:
            slow_byte = c.recv(1)
        except ConnectionResetError:
            slow_byte = b""
        assert slow_byte in (b"",) or slow_byte.startswith(b"H"), slow_byte
        c.close()
    for c in idle[32:]:
        c.close()
    # A kept-alive connection that idles past the timeout is closed too.
    k = socket.create_connection((host, int(port)))
    k.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    k.settimeout(5)
    first = k.recv(65536)
    assert first.startswith(b"HTTP/1.1 200"), first
    time.sleep(2.5)
    try:
        rest = k.recv(1)
    except ConnectionResetError:
        rest = b""
    assert rest == b"", "an idle kept-alive connection stayed open"
    k.close()
    m = metrics(s)
    assert m["treeon_http_connections_limited_total"] >= 1
    assert m["treeon_http_connections"] <= 2


def viewer_dir(tmp_path, outside):
    v = tmp_path / "viewer"
    (v / "cesium").mkdir(parents=True)
    (v / "index.html").write_text("<html></html>")
    (v / "cesium" / "Cesium.js").write_text("// cesium")
    (v / "app.js").write_text("console.log('treeon');")
    os.symlink(outside, v / "secret.txt")
    os.symlink(v / "app.js", v / "alias.js")
    return v


def test_viewer_links_out_of_the_folder_are_not_followed(fresh, tmp_path):
    _, start = fresh
    outside = tmp_path / "outside.txt"
    outside.write_text("root:x:0:0:secret")
    s = start("--viewer-dir", str(viewer_dir(tmp_path, outside)))
    status, h, body = s.get("/viewer/secret.txt")
    assert status == 404 and b"root:x" not in body
    assert json.loads(body)["error"] == "file_not_found"
    assert s.get("/viewer/alias.js")[0] == 200, "a link inside the folder is served"
    status, h, body = s.get("/viewer/app.js", {"Range": "bytes=9999-"})
    assert status == 416, status
    assert json.loads(body)["error"] == "range_not_satisfiable"
    assert h["content-range"] == "bytes */22"


def test_odd_headers_and_paths(fresh, demo_region):
    _, start = fresh
    _, trees = demo_region
    (z, x, y), _ = isolated_tile(trees)
    s = start("--admin-token", TOKEN)
    # The auth scheme is case-insensitive (RFC 9110).
    for scheme in ["bearer", "BEARER", "Bearer"]:
        status, _, raw = request(
            s, "/admin/purge", "POST",
            {"authorization": f"{scheme} {TOKEN}", "content-type": "application/json"},
            json.dumps({"all": True}).encode(),
        )
        assert status == 200, (scheme, raw)
    # Percent-encoded digits are not tile numbers.
    enc = "".join("%%%02X" % ord(c) for c in str(z))
    for path in [f"/trees/{enc}/{x}/{y}.las", f"/trees/{z}/{x}/{y}.%6Cas"]:
        status, _, body = s.get(path)
        assert status == 400 and json.loads(body)["error"] == "invalid_tile", (path, body)
    # A reasonable request id is echoed; an 8 KB one is replaced.
    _, h, _ = s.get("/healthz", {"x-request-id": "trace-42"})
    assert h["x-request-id"] == "trace-42"
    big = "a" * 8192
    _, h, _ = s.get("/healthz", {"x-request-id": big})
    assert h["x-request-id"] != big and len(h["x-request-id"]) == 36
    _, h, _ = s.get(f"/trees/{z}/{x}/{y}.las", {"x-request-id": big})
    assert h["x-request-id"] != big
    _, h, _ = s.get(f"/trees/{z}/{x}/{y}.las", {"x-request-id": big})  # the fast path
    assert h["x-treeon-cache"] == "hit" and h["x-request-id"] != big


def test_a_height_raster_too_small_for_a_tree_is_refused(demo_region, tmp_path):
    region, _ = demo_region
    dot = tmp_path / "dot.tif"
    subprocess.run(["gdal_translate", "-q", "-srcwin", "0", "0", "1", "1", str(region / "dsm.tif"), str(dot)], check=True)
    cfg = tmp_path / "dot.toml"
    cfg.write_text(
        f"""
[[datasets]]
name = "dot"
orthophoto = "{region / 'ortho.tif'}"
dsm = "{dot}"
"""
    )
    code, _, err = start_server(tmp_path / "d", args=["--config", str(cfg)], expect_start=False)
    assert code != 0 and "dot.tif" in err and "too small to hold a tree" in err, err


def test_gdal_messages_follow_the_log_format(demo_region, tmp_path):
    region, _ = demo_region
    whole = tmp_path / "whole.tif"
    subprocess.run(["gdal_create", "-q", "-of", "GTiff", "-ot", "Float32", "-outsize", "64", "64", "-burn", "5",
                    "-a_srs", "EPSG:31287", "-a_ullr", "0", "64", "64", "0", str(whole)], check=True)
    truncated = tmp_path / "truncated.tif"
    truncated.write_bytes(whole.read_bytes()[:2000])  # its strips cut off: GDAL's "ERROR 1" on read
    cfg = tmp_path / "bad.toml"
    cfg.write_text(f'[[datasets]]\nname = "broken"\northophoto = "{region / "ortho.tif"}"\ndsm = "{truncated}"\n')
    code, _, err = start_server(tmp_path / "d", args=["--config", str(cfg), "--log-format", "json"], expect_start=False)
    assert code != 0 and "truncated.tif" in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    raw_gdal = [line for line in lines if line.startswith(("ERROR ", "Warning "))]
    assert not raw_gdal, raw_gdal
    logged = [json.loads(line) for line in lines if line.startswith("{")]
    assert any(e.get("target") == "gdal" and "TIFFReadEncodedStrip" in e["fields"]["message"] for e in logged), lines


def vm_hwm_mb(pid):
    """The process's peak resident memory (VmHWM), MB."""
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) // 1024
    raise AssertionError("no VmHWM")


def sparse_dsm(path, side, centre):
    """A side × side Float32 tiled BigTIFF of 1 m cells round `centre`, no block written."""
    cx, cy = centre
    half = side // 2
    subprocess.run(
        ["gdal_create", "-q", "-of", "GTiff", "-ot", "Float32", "-outsize", str(side), str(side), "-bands", "1",
         "-a_nodata", "-9999", "-a_srs", "EPSG:31287", "-a_ullr", str(cx - half), str(cy + half), str(cx + half), str(cy - half),
         "-co", "TILED=YES", "-co", "SPARSE_OK=TRUE", "-co", "BIGTIFF=YES", "-co", "COMPRESS=DEFLATE", str(path)],
        check=True,
    )


def test_huge_rasters_are_checked_in_bounded_time_and_memory(demo_region, tmp_path):
    """Height rasters of any size are checked in bounded time and memory: a 10 000² all-nodata
    DSM is read whole and refused, naming the file; a 1 000 000² one (sparse: no block
    written) cannot be proven empty in bounded time, so it is served with a warning, and
    with the demo's heights written into it its trees are served (before: no log line for
    90 s and 1.33 GB, or 27 s and 1.3 GB; then 0.6–1.06 GB while the check's blocks filled
    GDAL's cache, 363 MB since they are dropped as it goes), and tiles and readiness probes at
    once stay within the bound."""
    region, trees = demo_region
    info = json.loads(subprocess.run(["gdalinfo", "-json", str(region / "dsm.tif")], capture_output=True, check=True, text=True).stdout)
    centre = [round(v) for v in info["cornerCoordinates"]["center"]]

    def config(dsm):
        cfg = tmp_path / (dsm.stem + ".toml")
        cfg.write_text(f'[[datasets]]\nname = "big"\northophoto = "{region / "ortho.tif"}"\ndsm = "{dsm}"\ndtm = "{region / "dtm.tif"}"\n')
        return cfg

    medium = tmp_path / "medium-dsm.tif"
    sparse_dsm(medium, 10_000, centre)
    began = time.time()
    code, _, err = start_server(tmp_path / "d0", args=["--config", str(config(medium))], expect_start=False)
    assert code != 0 and "medium-dsm.tif" in err and "only nodata" in err, err
    assert time.time() - began < 30

    huge = tmp_path / "huge-dsm.tif"
    sparse_dsm(huge, 1_000_000, centre)
    (z, x, y), _ = isolated_tile(trees)
    for written in [False, True]:
        if written:
            # The demo's heights written in (gdalwarp updates an existing file in place).
            subprocess.run(["gdalwarp", "-q", str(region / "dsm.tif"), str(huge)], check=True)
        began = time.time()
        s = start_server(tmp_path / f"d{int(written) + 1}", args=["--config", str(config(huge))], timeout=120)
        try:
            took = time.time() - began
            assert took < 30, took
            assert vm_hwm_mb(s.proc.pid) < 480
            # A 500 m patch in a 1000 km raster is beyond any bounded sample: warned either way.
            assert "may hold only nodata" in s.log(), s.log()
            assert "block index is large" in s.log(), s.log()
            status, h, _ = s.get(f"/trees/{z}/{x}/{y}.json")
            assert status == 200
            assert (int(h["x-treeon-trees"]) > 0) == written, h
            # Tiles at once share the file's one handle, and readiness probes read its first
            # cell (each handle reading this far in held 244 MB of block index: 0.63 GB after
            # nine tiles, 1.0 GB after four probes; a loaded start, whose warm-up reads
            # overlapped, 1.07 GB).
            near = [f"/trees/{z}/{x + dx}/{y + dy}.json" for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
            with concurrent.futures.ThreadPoolExecutor(len(near) + 4) as pool:
                got = list(pool.map(lambda p: s.get(p)[0], near + ["/readyz"] * 4))
            assert got == [200] * len(got), got
            assert vm_hwm_mb(s.proc.pid) < 480
        finally:
            assert s.stop() == 0


def raw_answer(server, request):
    """Sends raw bytes on a fresh connection; the answer's head and body."""
    host, port = server.url.removeprefix("http://").split(":")
    c = socket.create_connection((host, int(port)))
    c.settimeout(10)
    c.sendall(request)
    got = b""
    while True:
        try:
            part = c.recv(65536)
        except ConnectionResetError:
            break
        if not part:
            break
        got += part
    c.close()
    head, _, body = got.partition(b"\r\n\r\n")
    return head.decode(), body


def test_requests_hyper_cannot_parse_get_json_errors(server):
    for request, status, code in [
        (b"GET /healthz HTTP/1.1\r\nHo st: x\r\n\r\n", 400, "bad_request"),
        (b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"p" * 40_000 + b"\r\n\r\n", 431, "headers_too_large"),
    ]:
        head, body = raw_answer(server, request)
        assert head.startswith(f"HTTP/1.1 {status} "), head
        assert "content-type: application/json" in head, head
        assert json.loads(body)["error"] == code
    # An ordinary answer is untouched.
    head, body = raw_answer(server, b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
    assert head.startswith("HTTP/1.1 200 ") and json.loads(body) == {"status": "ok"}
