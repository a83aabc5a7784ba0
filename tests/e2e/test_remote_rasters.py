"""Remote rasters through GDAL's /vsicurl/: the demo DSM served over HTTP (with Range
requests, as object stores and CDNs serve them) by a loopback server."""

import http.server
import io
import re
import shutil
import threading
from pathlib import Path

import laspy

from conftest import start_server
from test_tiles import isolated_tile


class RangeHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with single-range `Range: bytes=a-b` support."""

    def log_message(self, *args):
        pass

    def send_head(self):
        rng = self.headers.get("Range")
        path = Path(self.translate_path(self.path))
        if not rng or not path.is_file():
            return super().send_head()
        m = re.match(r"bytes=(\d+)-(\d*)", rng)
        size = path.stat().st_size
        start = int(m.group(1))
        end = min(int(m.group(2)) if m.group(2) else size - 1, size - 1)
        f = open(path, "rb")
        f.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        self._remaining = end - start + 1
        return f

    def copyfile(self, source, outputfile):
        n = getattr(self, "_remaining", None)
        if n is None:
            return super().copyfile(source, outputfile)
        outputfile.write(source.read(n))


def test_dsm_over_vsicurl(demo_region, tmp_path):
    region, trees = demo_region
    served = tmp_path / "www"
    served.mkdir()
    shutil.copy(region / "dsm.tif", served / "dsm.tif")
    handler = lambda *a, **k: RangeHandler(*a, directory=str(served), **k)  # noqa: E731
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    url = f"/vsicurl/http://127.0.0.1:{httpd.server_address[1]}/dsm.tif"
    cfg = tmp_path / "remote.toml"
    cfg.write_text(
        f"""
[[datasets]]
name = "remote"
orthophoto = "{region / 'ortho.tif'}"
dsm = "{url}"
dtm = "{region / 'dtm.tif'}"
"""
    )
    env = {"GDAL_HTTP_MAX_RETRY": "0", "CPL_VSIL_CURL_ALLOWED_EXTENSIONS": ".tif", "NO_PROXY": "127.0.0.1"}
    s = start_server(tmp_path / "d", args=["--config", str(cfg)], env=env)
    try:
        (z, x, y), _ = isolated_tile(trees)
        status, headers, body = s.get(f"/trees/{z}/{x}/{y}.las")
        assert status == 200, body[:300]
        assert int(headers["x-treeon-trees"]) >= 1
        assert len(laspy.read(io.BytesIO(body)).points) > 1000
        assert s.get_json("/readyz")[0] == 200
    finally:
        assert s.stop() == 0
        httpd.shutdown()
