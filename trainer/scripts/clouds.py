#!/usr/bin/env python3
"""Saved clouds (`treeon-train eval --save-clouds DIR`) against the dataset's ground truth.

    clouds.py stats DATA DIR            per-cloud shape statistics, predicted vs gt.las
    clouds.py widen DIR OUT FACTOR      each cloud scaled about its vertical axis
    clouds.py thin DIR OUT VOXEL_M      one point per voxel of VOXEL_M metres

`widen` and `thin` write clouds that `treeon-train eval --clouds OUT` evaluates. Needs numpy
and laspy (tests/requirements.txt). docs/evaluation.md ("The observed surface") uses them.
"""

import glob
import os
import sys

import laspy
import numpy as np


def clouds(d):
    return sorted(glob.glob(os.path.join(d, "*.las")))


def xyz(las):
    return np.stack([las.x, las.y, las.z], 1)


def features(c):
    z = c[:, 2]
    r = np.hypot(c[:, 0] - c[:, 0].mean(), c[:, 1] - c[:, 1].mean())
    return {"z p2": np.percentile(z, 2), "z p50": np.median(z), "z p98": np.percentile(z, 98),
            "radius p50": np.median(r), "radius p90": np.percentile(r, 90)}


def stats(data, d):
    rows = []
    for p in clouds(d):
        i = int(os.path.basename(p)[:-4])
        gt = laspy.read(os.path.join(data, "samples", f"{i:05d}", "gt.las"))
        rows.append((features(xyz(laspy.read(p))), features(xyz(gt))))
    print(f"{len(rows)} clouds; metres")
    print(f"{'feature':12} {'predicted':>10} {'gt':>10} {'pred/gt':>8} {'corr':>6}")
    for k in rows[0][0]:
        a = np.array([r[0][k] for r in rows])
        b = np.array([r[1][k] for r in rows])
        print(f"{k:12} {a.mean():10.3f} {b.mean():10.3f} {a.mean() / b.mean():8.3f} "
              f"{np.corrcoef(a, b)[0, 1]:6.3f}")


def rewrite(d, out, change):
    os.makedirs(out, exist_ok=True)
    for p in clouds(d):
        las = laspy.read(p)
        change(las)
        las.write(os.path.join(out, os.path.basename(p)))


def widen(las, factor):
    x, y = np.asarray(las.x), np.asarray(las.y)
    cx, cy = x.mean(), y.mean()
    las.x, las.y = cx + factor * (x - cx), cy + factor * (y - cy)


def thin(las, voxel):
    key = np.floor(xyz(las) / voxel).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    las.points = las.points[np.sort(first)]


def main(argv):
    if len(argv) == 3 and argv[0] == "stats":
        stats(argv[1], argv[2])
    elif len(argv) == 4 and argv[0] in ("widen", "thin"):
        f = float(argv[3])
        rewrite(argv[1], argv[2], (lambda l: widen(l, f)) if argv[0] == "widen" else (lambda l: thin(l, f)))
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
