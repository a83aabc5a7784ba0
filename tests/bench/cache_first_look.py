"""Cache hits, first look (docs/benchmarks.md, "Cache hits and compression"): per format, one
cold request, gzip/br sizes, then 300 sequential cached requests (p50/p99, client included).

    .venv/bin/python tests/bench/cache_first_look.py

The server starts on a fresh data dir, so it generates the demo region first and every
tile starts cold. The binary is target/debug/treeon unless TREEON_BIN says.
"""
import json, sys, tempfile, time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
from conftest import start_server
from test_tiles import isolated_tile
d = Path(tempfile.mkdtemp()) / "data"
s = start_server(d)
region = [p for p in d.iterdir() if p.name.startswith("demo-region")][0]
trees = json.loads((region / "trees.json").read_text())
(z, x, y), _ = isolated_tile(trees)
for fmt in ["las", "laz", "glb", "json"]:
    path = f"/trees/{z}/{x}/{y}.{fmt}"
    t0 = time.perf_counter(); _, h, plain = s.get(path); cold = time.perf_counter() - t0
    sizes = {}
    for enc in ["gzip", "br"]:
        t0 = time.perf_counter()
        _, he, body = s.get(path, headers={"Accept-Encoding": enc})
        sizes[enc] = (len(body), he.get("content-encoding"), round((time.perf_counter() - t0) * 1000, 1))
    lat = []
    for _ in range(300):
        t0 = time.perf_counter(); st, hh, _ = s.get(path); lat.append(time.perf_counter() - t0)
        assert hh["x-treeon-cache"] == "hit"
    lat.sort()
    print(f"{fmt}: trees={h['x-treeon-trees']} identity={len(plain)} B cold={cold*1000:.0f} ms; gzip/br (bytes, enc, ms)={sizes}; "
          f"cached identity p50={lat[150]*1000:.2f} ms p99={lat[296]*1000:.2f} ms (sequential urllib, 300)")
s.stop()
