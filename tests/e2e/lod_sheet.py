#!/usr/bin/env python3
"""Side views of trees at every level of detail of an export, beside their full LAS clouds.

    lod_sheet.py EXPORT_DIR OUT.png [--trees N]

EXPORT_DIR is a `treeon export --formats glb,las --zoom TILESET_ZOOM` folder of the demo
region (EPSG:31287). Per tree (rows, the tallest first): the tile's LAS (every point) and
the glb of each level that holds the tree (the leaf, then one row per zoom up), each seen
from the south at 0.1 m per pixel, every point drawn as a disc as wide as its level's point
spacing (the leaf's geometric error; the LAS at 0.25 m, the viewer's base resolution), the
way CesiumJS's point-cloud attenuation draws them. Reads the glbs through
meshoptimizer's decoder (decode_meshopt.mjs) and the LAS with laspy.
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import laspy
import numpy as np
import pyproj
from PIL import Image, ImageDraw

sys.path.insert(0, str(Path(__file__).parent))
from test_formats import decode_glbs, glb_points, metadata, parse_glb  # noqa: E402
from test_tiles import DEMO_EPSG  # noqa: E402

M_PER_PX = 0.1
LAS_SPACING = 0.25


def side_view(xyz, rgb, centre_x, ground, spacing, width_m, height_m):
    """Points seen from the south (x across, z up), far first, each a disc `spacing` wide."""
    w, h = int(width_m / M_PER_PX), int(height_m / M_PER_PX)
    img = Image.new("RGB", (w, h), (235, 235, 235))
    draw = ImageDraw.Draw(img)
    r = max(0.5, spacing / M_PER_PX / 2)
    for i in np.argsort(-xyz[:, 1]):
        u = (xyz[i, 0] - centre_x + width_m / 2) / M_PER_PX
        v = h - 1 - (xyz[i, 2] - ground) / M_PER_PX
        draw.ellipse([u - r, v - r, u + r, v + r], fill=tuple(int(c) for c in rgb[i]))
    draw.line([(0, h - 1), (w, h - 1)], fill=(120, 100, 80))
    return img


def glb_trees(path, to_ds):
    """{tree id: (dataset-CRS xyz, sRGB)} of a glb, and its point spacing (None when empty)."""
    [plain] = decode_glbs([path])
    doc, binary = parse_glb(plain.read_bytes())
    if "meshes" not in doc:
        return {}
    ecef, linear = glb_points(doc, binary)
    _, ids, count, cols = metadata(doc, binary)
    # As treeon writes them: the dataset CRS to WGS84 in 2D, heights as ellipsoidal heights.
    lon, lat, h = to_ds[0].transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
    x, y = to_ds[1].transform(lon, lat)
    xyz = np.stack([x, y, h], 1)
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    rgb = np.clip(np.round(srgb * 255), 0, 255).astype(np.uint8)
    tree_of = cols["id"][:count][ids.astype(int)]
    return {int(t): (xyz[tree_of == t], rgb[tree_of == t]) for t in np.unique(tree_of)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("export", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--trees", type=int, default=4)
    args = ap.parse_args()
    ts = json.loads((args.export / "tileset.json").read_text())
    to_ds = (
        pyproj.Transformer.from_crs(4978, 4979, always_xy=True),
        pyproj.Transformer.from_crs(4326, DEMO_EPSG, always_xy=True),
    )

    # The content tiles by zoom with their spacing (the geometric error).
    spacing = {}
    def walk(n):
        if "content" in n:
            z = int(n["content"]["uri"].split("/")[1])
            spacing[z] = n["geometricError"]
        for c in n.get("children", []):
            walk(c)
    walk(ts["root"])
    leaf = max(spacing)
    levels = {}
    tmp = Path(tempfile.mkdtemp(prefix="treeon-lod-sheet-"))
    for z in sorted(spacing, reverse=True):
        for f in sorted((args.export / "trees" / str(z)).glob("*/*.glb")):
            copy = tmp / f"{z}-{f.parent.name}-{f.stem}.glb"
            copy.write_bytes(f.read_bytes())
            for t, pc in glb_trees(copy, to_ds).items():
                levels.setdefault(t, {})[z] = pc
    # The full clouds: every LAS of the leaf zoom.
    full = {}
    for f in sorted((args.export / "trees" / str(leaf)).glob("*/*.las")):
        las = laspy.read(f)
        ids = np.asarray(las.tree_id)
        xyz = np.stack([las.x, las.y, las.z], 1)
        rgb = (np.stack([las.red, las.green, las.blue], 1) >> 8).astype(np.uint8)
        for t in np.unique(ids):
            full[int(t)] = (xyz[ids == t], rgb[ids == t])
    trees = sorted(full, key=lambda t: -np.ptp(full[t][0][:, 2]))[: args.trees]
    columns = [("LAS", None)] + [(f"z{z}", z) for z in sorted(spacing, reverse=True)]
    panels = []
    for t in trees:
        xyz, _ = full[t]
        cx, ground = np.median(xyz[:, 0]), xyz[:, 2].min() - 0.5
        width = max(np.ptp(xyz[:, 0]), np.ptp(xyz[:, 1])) + 3
        height = np.ptp(xyz[:, 2]) + 2
        row = []
        for name, z in columns:
            pts, rgb = full[t] if z is None else levels[t][z]
            s = LAS_SPACING if z is None else spacing[z]
            img = side_view(pts, rgb, cx, ground, s, width, height)
            ImageDraw.Draw(img).text((4, 4), f"{name}: {len(pts)} points", fill=(0, 0, 0))
            row.append(img)
        panels.append(row)
    gap = 6
    pw = max(p.width for r in panels for p in r)
    ph = [max(p.height for p in r) for r in panels]
    page = Image.new("RGB", (len(columns) * (pw + gap) + gap, sum(ph) + gap * (len(ph) + 1)), "white")
    y = gap
    for r, h in zip(panels, ph):
        for i, p in enumerate(r):
            page.paste(p, (gap + i * (pw + gap), y + h - p.height))
        y += h + gap
    args.out.parent.mkdir(parents=True, exist_ok=True)
    page.save(args.out)
    print(f"{args.out}: {len(trees)} trees, columns {[c for c, _ in columns]}")


if __name__ == "__main__":
    main()
