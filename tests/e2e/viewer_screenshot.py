"""The README's screenshot: the demo region in the map viewer as `make demo` serves it (the
shipped network), rendered by headless Chromium through viewer_browser.mjs.

    TREEON_BIN=target/release/treeon .venv/bin/python tests/e2e/viewer_screenshot.py \
        [--model model/weights/local] [--out docs/img/viewer-trees.png] [--work DIR]

Starts `treeon serve --model MODEL --viewer-dir viewer/dist` on a fresh data dir (the demo
region is generated there), lists the trees of the tileset's content tiles from their GeoJSON
inventories, drives the browser on `/`, copies its trees.png to --out and prints the
browser's timings (seconds to the first frame with the trees: `trees_ready_s`).
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from conftest import ROOT, start_server

BROWSER = Path(__file__).with_name("viewer_browser.mjs")


def content_uris(node):
    """The content URIs of the leaves under a tileset node (each tree is in one leaf)."""
    uris = [node["content"]["uri"]] if "content" in node and not node.get("children") else []
    for child in node.get("children", []):
        uris += content_uris(child)
    return uris


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="model/weights/local")
    ap.add_argument("--out", default="docs/img/viewer-trees.png")
    ap.add_argument("--work", help="a folder for the data dir and the browser's output")
    args = ap.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="treeon-screenshot-"))
    work.mkdir(parents=True, exist_ok=True)
    server = start_server(
        work / "data",
        args=["--viewer-dir", str(ROOT / "viewer" / "dist"), "--model", str(ROOT / args.model)],
        timeout=600,
    )
    try:
        status, tileset = server.get_json("/tileset.json?tiling=explicit")
        assert status == 200, tileset
        apexes = []
        for uri in content_uris(tileset["root"]):
            status, fc = server.get_json("/" + uri.replace(".glb", ".json"))
            assert status == 200, fc
            for f in fc["features"]:
                lon, lat, h = f["geometry"]["coordinates"]
                apexes.append({"id": f["id"], "lon": lon, "lat": lat, "h": h})
        (work / "apexes.json").write_text(json.dumps(apexes))
        shots = work / "browser"
        shots.mkdir(exist_ok=True)
        run = subprocess.run(
            ["node", str(BROWSER), server.url + "/", str(shots), str(work / "apexes.json")],
            capture_output=True,
            text=True,
            timeout=1800,
            env={
                **os.environ,
                "CHROMIUM": shutil.which("chromium") or "/usr/bin/chromium",
                "TREEON_READY_TIMEOUT_S": "1500",
            },
        )
        if run.returncode != 0:
            sys.exit("browser failed:\n" + run.stderr[-4000:])
        result = json.loads(run.stdout.strip().splitlines()[-1])
        shutil.copyfile(shots / "trees.png", ROOT / args.out)
        print(json.dumps({"trees": len(apexes), "timings": result["timings"], "out": args.out}))
    finally:
        server.stop()


if __name__ == "__main__":
    main()
