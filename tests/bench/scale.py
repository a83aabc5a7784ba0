"""The service over a large mosaic (docs/benchmarks.md, "A 1 024 km² mosaic"): startup,
memory, tileset.json, subtrees and the bytes a viewer downloads. `make bench-scale` runs it.

    python3 tests/bench/scale.py [--bin target/release/treeon] [--copies 64] [--model DIR]

What it does, in order:
1. generates the demo region once (a 500 m square, EPSG:31287: orthophoto, DSM, DTM) in
   WORK/data by starting `treeon serve` there, and writes three VRTs that repeat it
   COPIES × COPIES times side by side (64: 32 km × 32 km = 1 024 km²; one source file,
   COPIES² sources per band), and a config serving them as one dataset;
2. starts `treeon serve` on that config with a fresh cache and times it until it listens,
   then reads its resident memory (VmRSS, /proc);
3. fetches tileset.json (time, bytes) and, for three views, every subtree from the root
   down to the view and every content tile a client at that view draws: the implicit
   tileset's content tiles covering a square of the mosaic's centre, at zoom 16 (1.6 km
   view: the coarsest level of detail), 17 (800 m) and 18 (400 m: the leaves), cold (first
   request) — each subtree's latency, and the bytes of tileset.json + subtrees + content;
4. fetches the 2.5D surface's raster tiles from the centre, cold, one at a time: 4 × 4
   orthophoto tiles at zoom 18 and 19 and 4 × 4 DSM heightmaps at 17 (each kind's first
   reported apart from the other 15's median and maximum);
5. reads VmRSS again, prints a Markdown report and writes WORK/results.json.

The content is the geometric stand-in's unless --model names the network's weights (a
cold tile then reconstructs every tree of the leaves under it). Only the Python standard
library; gdal-bin is not needed (the VRTs are written here).
"""

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def start(bin_, args, log):
    """`treeon serve ARGS` on an ephemeral port: (process, URL, seconds until it listened)."""
    t = time.perf_counter()
    proc = subprocess.Popen([str(bin_), "serve", "--listen", "127.0.0.1:0", *args], stdout=subprocess.PIPE,
                            stderr=open(log, "w"), text=True, env={**os.environ, "TREEON_LOG": "warn"})
    while True:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            raise SystemExit(f"server did not start: {Path(log).read_text()[-3000:]}")
        m = re.search(r"listening on (http://[^/\s]+)", line)
        if m:
            return proc, m.group(1), time.perf_counter() - t


def rss_mib(pid):
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def get(url):
    """(status, body, seconds)."""
    t = time.perf_counter()
    try:
        with urllib.request.urlopen(url, timeout=3600) as r:
            body = r.read()
            return r.status, body, time.perf_counter() - t
    except urllib.error.HTTPError as e:
        return e.code, e.read(), time.perf_counter() - t


def vrt(source, band_types, size, block, copies, geo, nodata):
    """A VRT repeating `source` (size × size pixels) copies × copies times."""
    w = size * copies
    bands = []
    for i, (kind, colour) in enumerate(band_types, start=1):
        srcs = []
        for r in range(copies):
            for c in range(copies):
                srcs.append(
                    f'<SimpleSource><SourceFilename relativeToVRT="0">{source}</SourceFilename>'
                    f"<SourceBand>{i}</SourceBand>"
                    f'<SrcRect xOff="0" yOff="0" xSize="{size}" ySize="{size}"/>'
                    f'<DstRect xOff="{c * size}" yOff="{r * size}" xSize="{size}" ySize="{size}"/></SimpleSource>'
                )
        nd = f"<NoDataValue>{nodata}</NoDataValue>" if nodata is not None else ""
        ci = f"<ColorInterp>{colour}</ColorInterp>" if colour else ""
        bands.append(f'<VRTRasterBand dataType="{kind}" band="{i}" blockXSize="{block}" blockYSize="{block}">{nd}{ci}{"".join(srcs)}</VRTRasterBand>')
    gt = ", ".join(repr(v) for v in geo)
    return (f'<VRTDataset rasterXSize="{w}" rasterYSize="{w}"><SRS>EPSG:31287</SRS>'
            f"<GeoTransform>{gt}</GeoTransform>{''.join(bands)}</VRTDataset>")


def mosaic(region, out, copies):
    """Writes ortho.vrt, dsm.vrt and dtm.vrt under `out` and returns the config's path."""
    spec = json.loads((region / "region.json").read_text())["spec"]
    size_m, ox, oy = spec["size_m"], spec["origin"][0], spec["origin"][1] + spec["size_m"]
    ortho_px = round(size_m / spec["ortho_res_m"])
    dsm_px = round(size_m / spec["dsm_res_m"])
    out.mkdir(parents=True, exist_ok=True)
    rgb = [("Byte", "Red"), ("Byte", "Green"), ("Byte", "Blue")]
    (out / "ortho.vrt").write_text(vrt(region / "ortho.tif", rgb, ortho_px, 256, copies,
                                       (ox, size_m / ortho_px, 0.0, oy, 0.0, -size_m / ortho_px), None))
    for name in ["dsm", "dtm"]:
        (out / f"{name}.vrt").write_text(vrt(region / f"{name}.tif", [("Float32", None)], dsm_px, 256, copies,
                                             (ox, size_m / dsm_px, 0.0, oy, 0.0, -size_m / dsm_px), -9999))
    cfg = out / "treeon.toml"
    cfg.write_text(f'[[datasets]]\nname = "mosaic"\northophoto = "{out / "ortho.vrt"}"\n'
                   f'dsm = "{out / "dsm.vrt"}"\ndtm = "{out / "dtm.vrt"}"\n')
    return cfg, (ox, oy - copies * size_m, ox + copies * size_m, oy)


def geographic_tile(z, lon, lat):
    n = 2**z
    return z, int((lon + 180) / 360 * n), int((lat + 90) / 180 * n)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=str(ROOT / "target" / "release" / "treeon"))
    ap.add_argument("--copies", type=int, default=64)
    ap.add_argument("--model", help="the network's weights (default: the geometric stand-in)")
    ap.add_argument("--work", help="working folder (default: a temporary one)")
    args = ap.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="treeon-scale-")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    data = work / "data"
    # 1. The demo region, generated by a first start.
    if not list(data.glob("demo-region-*/dsm.tif")):
        p, _, _ = start(args.bin, ["--data-dir", str(data)], work / "demo.log")
        p.terminate()
        p.wait()
    region = sorted(data.glob("demo-region-*/dsm.tif"))[-1].parent
    cfg, box = mosaic(region, work / "mosaic", args.copies)
    area_km2 = (box[2] - box[0]) * (box[3] - box[1]) / 1e6

    # 2. Startup and memory.
    cache = work / "cache"
    shutil.rmtree(cache, ignore_errors=True)
    serve = ["--config", str(cfg), "--data-dir", str(cache)]
    if args.model:
        serve += ["--model", args.model]
    proc, url, startup_s = start(args.bin, serve, work / "serve.log")
    results = {"area_km2": area_km2, "copies": args.copies, "startup_s": startup_s,
               "rss_after_start_mib": rss_mib(proc.pid), "model": args.model or "stand-in"}
    try:
        # 3. tileset.json, then three views.
        status, body, secs = get(url + "/tileset.json")
        assert status == 200, body[:300]
        ts = json.loads(body)
        results["tileset"] = {"bytes": len(body), "ms": secs * 1e3}
        _, dsets, _ = get(url + "/datasets")
        bounds = json.loads(dsets)["datasets"][0]["bounds"]  # WGS84 west, south, east, north
        lon, lat = (bounds[0] + bounds[2]) / 2, (bounds[1] + bounds[3]) / 2
        n = ts["root"]["implicitTiling"]["subtreeLevels"]
        sizes, cold_ms = {}, []  # subtree → bytes; cold latencies (first requests)

        def subtree(key):
            if key not in sizes:
                status, body, secs = get(url + "/subtrees/%d/%d/%d.subtree" % key)
                assert status == 200, (key, body[:300])
                sizes[key] = len(body)
                cold_ms.append((secs * 1e3, len(cold_ms) + 1, key))
            return sizes[key]

        views = []
        for z, side_m in [(16, 1600), (17, 800), (18, 400)]:
            dlat = side_m / 2 / 6_371_000 * 180 / math.pi
            dlon = dlat / math.cos(math.radians(lat))
            _, x0, y0 = geographic_tile(z, lon - dlon, lat - dlat)
            _, x1, y1 = geographic_tile(z, lon + dlon, lat + dlat)
            # The subtrees from the root down to the view's tiles (what a fresh client asks).
            needed = {(level, x >> (z - level), y >> (z - level))
                      for x in range(x0, x1 + 1) for y in range(y0, y1 + 1) for level in range(0, z + 1, n)}
            sub_bytes = sum(subtree(k) for k in sorted(needed))
            t = time.perf_counter()
            tiles, content_bytes = 0, 0
            for x in range(x0, x1 + 1):
                for y in range(y0, y1 + 1):
                    status, body, _ = get(url + f"/content/{z}/{x}/{y}.glb")
                    assert status == 200, ((z, x, y), body[:300])
                    tiles += 1
                    content_bytes += len(body)
            views.append({"zoom": z, "view_m": side_m, "content_tiles": tiles, "content_bytes": content_bytes,
                          "content_cold_s": time.perf_counter() - t, "subtrees": len(needed),
                          "subtree_bytes": sub_bytes})
        results["views"] = views
        # More subtrees, cold: the ones with content (a window read each) around the views.
        leaf = ts["root"]["implicitTiling"]["availableLevels"] - 1
        for level in range(0, leaf + 1, n):
            if level < leaf - 2 - n + 1:
                continue
            _, cx, cy = geographic_tile(level, lon, lat)
            for dx in range(-3, 4):
                for dy in range(-3, 4):
                    subtree((level, cx + dx, cy + dy))
        all_ms = sorted(ms for ms, _, _ in cold_ms)
        results["subtrees_cold_ms"] = {"count": len(all_ms), "p50": all_ms[len(all_ms) // 2],
                                       "p90": all_ms[int(0.9 * len(all_ms))], "max": all_ms[-1],
                                       # The slowest three: ms, which request of the process it was, the subtree.
                                       "slowest": [[round(ms, 1), nth, "%d/%d/%d" % key]
                                                   for ms, nth, key in sorted(cold_ms, reverse=True)[:3]]}
        # Warm: the same subtrees again (from the cache).
        warm = sorted(get(url + "/subtrees/%d/%d/%d.subtree" % k)[2] * 1e3 for k in sorted(sizes)[:50])
        results["subtrees_warm_ms"] = {"p50": warm[len(warm) // 2], "max": warm[-1]}
        # The 2.5D surface's raster tiles from the centre, cold: 4 × 4 of each kind.
        rasters = {}
        for kind, ext, z in [("ortho", "png", 18), ("ortho", "png", 19), ("heights", "f32", 17)]:
            n_tiles = 2**z
            x0 = int((lon + 180) / 360 * n_tiles)
            y0 = int((1 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2 * n_tiles)
            ms = []
            for dx in range(4):
                for dy in range(4):
                    status, body, secs = get(url + f"/datasets/mosaic/{kind}/{z}/{x0 + dx}/{y0 + dy}.{ext}")
                    assert status == 200, ((kind, z), body[:300])
                    ms.append(secs * 1e3)
            first, rest = ms[0], sorted(ms[1:])
            rasters[f"{kind} z{z}"] = {"first": first, "p50": rest[len(rest) // 2], "max": rest[-1]}
        results["raster_tiles_cold_ms"] = rasters
        results["rss_after_views_mib"] = rss_mib(proc.pid)
    finally:
        proc.terminate()
        proc.wait()
    (work / "results.json").write_text(json.dumps(results, indent=1))
    r = results
    print(f"mosaic: {r['copies']}² copies of the demo region, {r['area_km2']:.0f} km² "
          f"({r['model']}); work folder {work}\n")
    print("| measure | value |\n|---|---|")
    print(f"| startup (spawn → listening) | {r['startup_s']:.2f} s |")
    print(f"| RSS after startup / after the views | {r['rss_after_start_mib']:.0f} / {r['rss_after_views_mib']:.0f} MiB |")
    print(f"| tileset.json | {r['tileset']['bytes']} bytes, {r['tileset']['ms']:.1f} ms |")
    s = r["subtrees_cold_ms"]
    slow = ", ".join(f"{ms} ms (request {nth}, {key})" for ms, nth, key in s["slowest"])
    print(f"| subtrees cold ({s['count']}) | p50 {s['p50']:.1f} ms, p90 {s['p90']:.1f} ms, max {s['max']:.1f} ms; slowest: {slow} |")
    w = r["subtrees_warm_ms"]
    print(f"| subtrees from the cache | p50 {w['p50']:.1f} ms, max {w['max']:.1f} ms |")
    for name, t in r["raster_tiles_cold_ms"].items():
        print(f"| {name} raster tiles cold (16) | first {t['first']:.1f} ms; the other 15: p50 {t['p50']:.1f} ms, max {t['max']:.1f} ms |")
    print("\n| view | content tiles (zoom) | content bytes | subtrees (bytes) | all a viewer downloads | content cold |")
    print("|---|---|---|---|---|---|")
    for v in r["views"]:
        total = v["content_bytes"] + v["subtree_bytes"] + r["tileset"]["bytes"]
        print(f"| {v['view_m']} m square | {v['content_tiles']} (z{v['zoom']}) | {v['content_bytes']} | "
              f"{v['subtrees']} ({v['subtree_bytes']}) | {total} | {v['content_cold_s']:.1f} s |")


if __name__ == "__main__":
    sys.exit(main())
