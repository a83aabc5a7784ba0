#!/usr/bin/env python3
"""Saved clouds (`treeon-train eval --save-clouds DIR`) against the dataset's ground truth.

    clouds.py stats DATA DIR            per-cloud shape statistics, predicted vs gt.las
    clouds.py errors DATA DIR [EPS]     where the clouds miss at F1's threshold EPS (0.02, the
                                        ground truth's unit cube): wrong points inside and
                                        outside the truth's convex hull, missed ground truth
                                        by height and radius
    clouds.py widen DIR OUT FACTOR      each cloud scaled about its vertical axis
    clouds.py thin DIR OUT VOXEL_M      one point per voxel of VOXEL_M metres
    clouds.py sheet DATA OUT.png DIR...  per tree: orthophoto crop | side view of gt.las |
                                        side view of each DIR's cloud (looking north)
    clouds.py trunks DATA OUT.png DIR...  per tree: the lowest half of the truth's height in a
                                        4 m square about the trunk's foot, seen from the south with
                                        3-pixel dots: truth | each DIR's cloud (trunk colours)
    clouds.py slices DATA OUT.png SLAB_M DIR...
                                        the same, of the points within SLAB_M of the apex's
                                        north-south position only (a vertical cut: what lies
                                        inside the crown)
    clouds.py shadows DATA DIR          how well each cloud's shadow, cast on flat ground with
                                        the first sun, matches the sample's rendered one on the
                                        visible ground (IoU, median), beside the truth's own
    clouds.py grids DATA                how far the samples' raster grids differ from their
                                        footprints, and dsm.png's height step
    clouds.py swap DATA DIR OUT FRACTION upper|lower|lower-other
                                        each cloud with its part above (upper) or below
                                        (lower) FRACTION of the truth's height replaced by
                                        the truth's own points: which part's errors cost COV;
                                        lower-other: by another tree's (same species, nearest
                                        height, scaled), a real structure but not this tree's
    clouds.py taken TREES.CSV [DATA]    from `eval --csv`: which test trees COV takes the clouds
                                        for (own tree, same species, height ratio), by species;
                                        how many of the others land on trees already taken;
                                        with DATA, the crown base and diameter of the trees
                                        taken against the clouds' own
    clouds.py heights DATA DIR          how the clouds' points are shared over ten height bands
                                        of the crown's measured top, against the truth's
                                        (mean log ratio per band, all trees and per species)
    clouds.py reshare DATA DIR OUT truth|species|knn
                                        each cloud thinned where it holds more than a
                                        predicted share of its points in a height band: the
                                        truth's own shares (an oracle), its species' mean over
                                        DATA's trees before the clouds', or the mean of the 15
                                        training trees nearest in what the inputs show (the
                                        crown's height profile, top, size, orthophoto colour)
    clouds.py offsets DATA DIR OUT RADIUS_M own|species [all|z|xy|upper|lower|skin|inner]
                                        each cloud moved by the offsets from its points to
                                        their nearest truth points, smoothed over RADIUS_M
                                        (a Gaussian over 800 anchor points): how much a
                                        crown-scale correction of where the mass lies is
                                        worth. own: the tree's own offsets (an oracle);
                                        species: the mean field of the 5 other clouds of its
                                        species nearest in height, scaled to it (the part a
                                        species shares). z / xy: only that component; upper
                                        / lower: only the points above / below half the
                                        truth's height; skin / inner: only the points
                                        within / deeper than 1 m under the truth's top in
                                        their 1 m column (the part a height model sees;
                                        points above the top or in a column without truth
                                        count as skin)
    clouds.py feet DATA DIR [BEFORE]    where the clouds end below: lowest point over the
                                        truth's, the share of points low down, the trunk's
                                        colour; with BEFORE (another run's clouds of the same
                                        trees), how near the truth's trunk foot the clouds
                                        end that BEFORE left hanging
    clouds.py trunk DATA DIR            the bare trunk under the crown (the truth's bark below its
                                        lowest foliage, at least 1 m of it), cloud against
                                        truth in its height band (clouds with no points
                                        there left out), and its mean colour by species: half-width (median distance
                                        from each 0.5 m slice's centre), how far the slice
                                        centres stray from a straight axis, and the two axes'
                                        distance
    clouds.py foot DATA [FIRST]         where the truth's trunk foot (its bare trunk's lowest
                                        slice) lies from the apex and from the crown's
                                        centre (the mean of the DSM cloud, dsm_points.las),
                                        over the samples from FIRST on (all) that have a bare
                                        trunk of 1 m or more, and per species
    clouds.py bases DATA DIR            where the crown starts above its bare trunk, by species:
                                        the truth's lowest foliage, the same rule as
                                        `quality::crown_base` on the truth and on the cloud,
                                        and the cloud's base less the truth's (medians)
    clouds.py oracle DATA OUT TAU [TEST_TREES [LIMIT]]
                                        what a perfect occupancy network trained at label
                                        threshold TAU would output for each test tree

`widen`, `thin`, `swap`, `reshare`, `offsets` and `oracle` write clouds that `treeon-train eval --clouds OUT` evaluates.
Needs numpy, laspy and scipy (tests/requirements.txt). docs/evaluation.md ("The observed
surface", "The label threshold", "Where the mass lies at crown scale", "The crown's own
slope") uses them.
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


def raster_corner(rec, px, res):
    """The north-west corner of a sample's raster of px × px cells of res metres: whole
    cells about the window's centre (`TreeRecord::raster_window` in the trainer)."""
    half = px * res / 2
    return rec["window_centre"][0] - half, rec["window_centre"][1] + half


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


def errors(data, d, eps=0.02):
    """Points further than `eps` from the truth (inside / outside its convex hull) and
    ground-truth points with no cloud point within `eps` (by tenth of the tree's height and
    of its radius, the 95th percentile about the trunk's axis), in the truth's unit cube."""
    import json
    from scipy.spatial import Delaunay, cKDTree
    n_p = wrong = inside = far_p = n_g = missed = far_g = 0
    by_h, miss_h, by_r, miss_r = (np.zeros(10) for _ in range(4))
    for p in clouds(d):
        sample = os.path.join(data, "samples", os.path.basename(p)[:-4])
        cube = json.load(open(os.path.join(sample, "tree.json")))["gt_unit_cube"]
        unit = lambda v: (v - np.array(cube["centre"])) / cube["scale"] + 0.5
        g, c = unit(xyz(laspy.read(os.path.join(sample, "gt.las")))), unit(xyz(laspy.read(p)))
        dp, _ = cKDTree(g).query(c)
        dg, _ = cKDTree(c).query(g)
        w = dp > eps
        n_p, wrong, far_p = n_p + len(c), wrong + w.sum(), far_p + (dp > 2 * eps).sum()
        inside += (w & (Delaunay(g).find_simplex(c) >= 0)).sum()
        m = dg > eps
        n_g, missed, far_g = n_g + len(g), missed + m.sum(), far_g + (dg > 2 * eps).sum()
        z = (g[:, 2] - g[:, 2].min()) / max(np.ptp(g[:, 2]), 1e-9)
        r = np.hypot(*(g[:, :2] - np.median(g[z < 0.1, :2], 0)).T)
        r = r / max(np.percentile(r, 95), 1e-9)
        for v, by, miss in [(z, by_h, miss_h), (r, by_r, miss_r)]:
            b = np.minimum((v * 10).astype(int), 9)
            np.add.at(by, b, 1)
            np.add.at(miss, b, m)
    print(f"{len(clouds(d))} clouds, eps {eps}")
    print(f"points wrong {wrong / n_p:.3f}: inside the truth's hull {inside / n_p:.3f}, "
          f"outside {(wrong - inside) / n_p:.3f}; by more than 2 eps {far_p / n_p:.3f}")
    print(f"ground truth missed {missed / n_g:.3f}; by more than 2 eps {far_g / n_g:.3f}")
    for name, by, miss in [("height", by_h, miss_h), ("radius", by_r, miss_r)]:
        print(f"by tenth of {name}: share of the truth / of it missed")
        print("  " + " ".join(f"{a / n_g:.2f}/{b / max(a, 1):.2f}" for a, b in zip(by, miss)))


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


def oracle(data, out, tau, test_trees=500, limit=None, queries=400_000, cells=48):
    """Per test tree: the queries a perfect network labels occupied (closer than `tau` to a
    ground-truth point in the DSM's unit cube, as `fit` labels them), chosen as the engine's
    spread top-K chooses (one per `cells`^3 cell, then a second per cell, … up to K, K from
    the DSM's hull volume), in the tree's metres with the nearest ground-truth colour."""
    import json
    from scipy.spatial import ConvexHull, cKDTree
    samples = sorted(glob.glob(os.path.join(data, "samples", "*")))[-test_trees:]
    os.makedirs(out, exist_ok=True)
    for d in samples[:limit]:
        rec = json.load(open(os.path.join(d, "tree.json")))
        rng = np.random.default_rng(rec["index"])
        gt = laspy.read(os.path.join(d, "gt.las"))
        cube = rec["dsm_unit_cube"]
        centre, scale = np.array(cube["centre"]), cube["scale"]
        in_cube = lambda m: (m - centre) / scale + 0.5
        near = cKDTree(in_cube(xyz(gt)))
        q = rng.random((queries, 3))
        dist, idx = near.query(q)
        occ, idx = q[dist < tau], idx[dist < tau]
        order = rng.permutation(len(occ))
        key = np.floor(occ[order] * cells).astype(np.int64) @ np.array([cells * cells, cells, 1])
        # Rank within the cell: 0 for the first query of each cell, 1 for the second, …
        sort = np.argsort(key, kind="stable")
        starts = np.r_[0, np.flatnonzero(np.diff(key[sort])) + 1]
        rank = np.empty(len(key), np.int64)
        rank[sort] = np.arange(len(key)) - np.repeat(starts, np.diff(np.r_[starts, len(key)]))
        hull = ConvexHull(in_cube(xyz(laspy.read(os.path.join(d, "dsm_points.las"))))).volume
        k = int(np.clip(50_000 * hull, 5_000, 12_000))
        chosen = order[np.argsort(rank, kind="stable")[:k]]
        las = laspy.LasData(laspy.LasHeader(point_format=2, version="1.2"))
        las.header.scales = [0.001] * 3
        m = (occ[chosen] - 0.5) * scale + centre
        las.x, las.y, las.z = m[:, 0], m[:, 1], m[:, 2]
        las.red, las.green, las.blue = (np.asarray(getattr(gt, c))[idx[chosen]] for c in ("red", "green", "blue"))
        las.write(os.path.join(out, os.path.basename(d) + ".las"))


PANEL = 200


def side_view(points, colours, half, top, dot=1):
    """A side view looking north (x across, z up), far points first, in [-half, half] x [0, top],
    each point a square of dot pixels."""
    from PIL import Image
    img = np.full((PANEL, PANEL, 3), 235, np.uint8)
    scale = (PANEL - 1) / max(2 * half, top)
    order = np.argsort(-points[:, 1])  # the nearest (southmost) points drawn last
    u = np.round((points[order, 0] + half) * scale).astype(int)
    v = np.round(PANEL - 1 - points[order, 2] * scale).astype(int)
    for dv in range(dot):
        for du in range(dot):
            uu, vv = u + du - dot // 2, v + dv - dot // 2
            ok = (uu >= 0) & (uu < PANEL) & (vv >= 0) & (vv < PANEL)
            img[vv[ok], uu[ok]] = colours[order][ok]
    img[PANEL - 1, :] = (120, 100, 80)  # the ground
    return Image.fromarray(img)


def las_points(path):
    las = laspy.read(path)
    rgb = np.stack([las.red, las.green, las.blue], 1)
    rgb = (rgb >> 8 if rgb.max() > 255 else rgb).astype(np.uint8)
    return xyz(las), rgb


def swap(data, d, out, fraction, part):
    """Each cloud of `d` with its `part` of the truth's height replaced by the truth's points;
    part "lower-other": by the lower part of another tree's truth (the same species, the
    nearest height among DIR's trees), scaled to this tree's height — a real tree's
    structure, but not this tree's."""
    import json
    os.makedirs(out, exist_ok=True)
    names = [os.path.basename(p)[:-4] for p in clouds(d)]
    rec = {n: json.load(open(os.path.join(data, "samples", n, "tree.json"))) for n in names}
    donors = 0
    for name in names:
        las = laspy.read(os.path.join(d, name + ".las"))
        donor, scale = name, 1.0
        if part == "lower-other":
            others = [n for n in names if n != name and rec[n]["species"] == rec[name]["species"]]
            if others:
                donor = min(others, key=lambda n: abs(rec[n]["height_m"] - rec[name]["height_m"]))
                donors += 1
        gt = laspy.read(os.path.join(data, "samples", donor, "gt.las"))
        own_top = float(np.max(laspy.read(os.path.join(data, "samples", name, "gt.las")).z))
        scale = own_top / float(np.max(gt.z))  # the trunk foot is each frame's origin
        cut = fraction * own_top
        z = np.asarray(las.z)
        keep = z < cut if part == "upper" else z >= cut
        gz = np.asarray(gt.z) * scale
        take = gz >= cut if part == "upper" else gz < cut
        truth = {"x": np.asarray(gt.x) * scale, "y": np.asarray(gt.y) * scale, "z": gz}
        merged = laspy.LasData(laspy.LasHeader(point_format=las.header.point_format,
                                               version=las.header.version))
        merged.header.offsets, merged.header.scales = las.header.offsets, las.header.scales
        for a in ("x", "y", "z", "red", "green", "blue"):
            theirs = truth[a] if a in truth else np.asarray(getattr(gt, a))
            setattr(merged, a, np.concatenate([np.asarray(getattr(las, a))[keep], theirs[take]]))
        merged.write(os.path.join(out, name + ".las"))
    if part == "lower-other":
        print(f"{donors} of {len(names)} trees took another tree's lower part "
              f"(the rest, with no other tree of their species, their own)")


def visible_ground(sample, rec, n):
    """The pixels of the sample's n × n orthophoto grid whose dsm.tif cell (heights above the
    local ground, Float32) is under 1 m: the ground the crown leaves visible. Each pixel's
    centre is looked up in the height raster, both grids placed as `raster_corner` places them."""
    from PIL import Image
    dsm = np.array(Image.open(os.path.join(sample, "dsm.tif")), np.float32)
    ow, on = raster_corner(rec, rec["ortho_px"], rec["ortho_res_m"])
    dw, dn = raster_corner(rec, rec["dsm_px"], rec["dsm_res_m"])
    centre = (np.arange(n) + 0.5) * rec["ortho_px"] * rec["ortho_res_m"] / n
    cols = np.clip(np.floor((ow + centre - dw) / rec["dsm_res_m"]).astype(int), 0, dsm.shape[1] - 1)
    rows = np.clip(np.floor((dn - (on - centre)) / rec["dsm_res_m"]).astype(int), 0, dsm.shape[0] - 1)
    return dsm[np.ix_(rows, cols)] < 1.0


def ground_and_shadow(sample, rec):
    """The sample's visible ground (`visible_ground`) and its rendered shadow (lit < 0.5) on
    the first sun's orthophoto grid."""
    from PIL import Image
    lit = np.asarray(Image.open(os.path.join(sample, rec["suns"][0]["shadow"]))).astype(float) / 255.0
    ground = visible_ground(sample, rec, lit.shape[0])
    return ground, (lit < 0.5) & ground


def cast(points, rec, n, spread=2):
    """The pixels of the first sun's orthophoto grid where the points' shadows fall on flat
    ground, grown by `spread` pixels to close the gaps between points."""
    sx, sy, sz = rec["suns"][0]["vector"]
    px = 1.0 / rec["ortho_res_m"]
    west, north = raster_corner(rec, rec["ortho_px"], rec["ortho_res_m"])
    gx = points[:, 0] - points[:, 2] * sx / sz
    gy = points[:, 1] - points[:, 2] * sy / sz
    col, row = np.floor((gx - west) * px).astype(int), np.floor((north - gy) * px).astype(int)
    ok = (col >= 0) & (col < n) & (row >= 0) & (row < n)
    hit = np.zeros((n, n), bool)
    hit[row[ok], col[ok]] = True
    from scipy.ndimage import binary_dilation
    return binary_dilation(hit, np.ones((2 * spread + 1, 2 * spread + 1), bool))


def shadows(data, d):
    import json
    ious = []
    for p in clouds(d):
        sample = os.path.join(data, "samples", os.path.basename(p)[:-4])
        rec = json.load(open(os.path.join(sample, "tree.json")))
        ground, seen = ground_and_shadow(sample, rec)
        if seen.sum() < 20:
            continue  # the shadow falls under the crown or out of the crop
        row = []
        for pts in (xyz(laspy.read(p)), xyz(laspy.read(os.path.join(sample, "gt.las")))):
            shade = cast(pts, rec, ground.shape[0]) & ground
            row.append((shade & seen).sum() / (shade | seen).sum())
        ious.append(row)
    if not ious:
        sys.exit("no cloud's tree casts a shadow on visible ground")
    r = np.array(ious)
    print(f"{len(r)} clouds with a shadow on visible ground; shadow IoU median {np.median(r[:, 0]):.3f} "
          f"(truth {np.median(r[:, 1]):.3f}), 10th percentile {np.percentile(r[:, 0], 10):.3f} "
          f"(truth {np.percentile(r[:, 1], 10):.3f})")


def sheet(data, out, dirs, gap=6, slab=None):
    import json
    from PIL import Image
    names = sorted(os.path.basename(p) for p in clouds(dirs[0]))
    cols = 2 + len(dirs)
    page = Image.new("RGB", (cols * PANEL + (cols + 1) * gap, len(names) * (PANEL + gap) + gap), "white")
    for row, name in enumerate(names):
        sample = os.path.join(data, "samples", name[:-4])
        rec = json.load(open(os.path.join(sample, "tree.json")))
        gt, gt_rgb = las_points(os.path.join(sample, "gt.las"))
        ax, ay = rec["apex"][0], rec["apex"][1]
        centre = np.array([ax, ay, 0.0])
        half = 1.1 * max(np.abs(gt[:, :2] - centre[:2]).max(), 1.0)
        top = 1.05 * gt[:, 2].max()
        # The orthophoto around the apex, the side views' ground width.
        ortho = Image.open(os.path.join(sample, "ortho_00.png")).convert("RGB")
        px_per_m = 1.0 / rec["ortho_res_m"]
        west, north = raster_corner(rec, rec["ortho_px"], rec["ortho_res_m"])
        c, r = (ax - west) * px_per_m, (north - ay) * px_per_m
        h = max(2 * half, top) / 2 * px_per_m
        crop = ortho.crop((int(c - h), int(r - h), int(c + h), int(r + h))).resize((PANEL, PANEL))
        y0 = gap + row * (PANEL + gap)
        cut = (lambda p: np.abs(p[:, 1] - ay) < slab) if slab else (lambda p: np.ones(len(p), bool))
        page.paste(crop, (gap, y0))
        page.paste(side_view(gt[cut(gt)] - centre, gt_rgb[cut(gt)], half, top), (2 * gap + PANEL, y0))
        for k, d in enumerate(dirs):
            pts, rgb = las_points(os.path.join(d, name))
            page.paste(side_view(pts[cut(pts)] - centre, rgb[cut(pts)], half, top),
                       ((3 + k) * gap + (2 + k) * PANEL, y0))
    page.save(out)


def trunks(data, out, dirs, gap=6, reach=2.0):
    """Per tree: what lies within REACH metres of the trunk's foot (the frame's origin) east-west
    and north-south in the lowest half of the truth's height, seen from the south with 3-pixel dots:
    truth | each DIR's cloud (the trunk's colour, which full side views draw too small to
    see)."""
    from PIL import Image
    names = sorted(os.path.basename(p) for p in clouds(dirs[0]))
    cols = 1 + len(dirs)
    page = Image.new("RGB", (cols * PANEL + (cols + 1) * gap, len(names) * (PANEL + gap) + gap), "white")
    for row, name in enumerate(names):
        gt, gt_rgb = las_points(os.path.join(data, "samples", name[:-4], "gt.las"))
        top = 0.5 * gt[:, 2].max()
        half = max(reach, top / 2)
        y0 = gap + row * (PANEL + gap)
        for k, (pts, rgb) in enumerate([(gt, gt_rgb)] + [las_points(os.path.join(d, name)) for d in dirs]):
            m = (np.abs(pts[:, 0]) < reach) & (np.abs(pts[:, 1]) < reach) & (pts[:, 2] < top)
            page.paste(side_view(pts[m], rgb[m], half, top, dot=3), ((1 + k) * gap + k * PANEL, y0))
    page.save(out)


def grids(data):
    """How far each sample's rasters (whole cells about the window's centre) differ from its
    footprint, and the height step of its 8-bit dsm.png: medians, 90th percentiles, maxima."""
    import json
    rows = []
    for f in sorted(glob.glob(os.path.join(data, "samples", "*", "tree.json"))):
        t = json.load(open(f))
        rows.append((abs(t["dsm_px"] * t["dsm_res_m"] / t["footprint_m"] - 1),
                     abs(t["ortho_px"] * t["ortho_res_m"] / t["footprint_m"] - 1),
                     t["dsm_png_max_m"] / 255))
    a = np.array(rows)
    for i, name in enumerate(["DSM grid against footprint (share)", "orthophoto grid against footprint (share)",
                              "dsm.png height step (m)"]):
        print(f"{name}: median {np.median(a[:, i]):.4f}, p90 {np.percentile(a[:, i], 90):.4f}, "
              f"max {a[:, i].max():.4f} over {len(a)} samples")


BANDS = 10


def crown_inputs(data, index):
    """What the inputs show of sample `index`: (features, the truth's shares by band, species,
    the crown's top). The crown is the cells holding DSM points, its top their highest
    dsm.tif height, as `treeon-train` takes them; bands are tenths of that top."""
    import json
    from PIL import Image
    s = os.path.join(data, "samples", f"{index:05d}")
    r = json.load(open(os.path.join(s, "tree.json")))
    n, res = r["dsm_px"], r["dsm_res_m"]
    h = np.array(Image.open(os.path.join(s, "dsm.tif")), np.float32)
    west, north = raster_corner(r, n, res)
    dp = xyz(laspy.read(os.path.join(s, "dsm_points.las")))
    c, rr = np.floor((dp[:, 0] - west) / res).astype(int), np.floor((north - dp[:, 1]) / res).astype(int)
    ok = (c >= 0) & (rr >= 0) & (c < n) & (rr < n)
    crown = np.zeros((n, n), bool)
    crown[rr[ok], c[ok]] = True
    hc = h[crown]
    top = float(hc.max())
    profile = [(hc >= level * top).mean() for level in np.arange(0.05, 1.0, 0.1)]
    img = np.asarray(Image.open(os.path.join(s, "ortho_00.png")).convert("RGB"), np.float32) / 255
    op, ores = r["ortho_px"], r["ortho_res_m"]
    ow, on = raster_corner(r, op, ores)
    ys, xs = np.nonzero(crown)
    cx, cy = west + (xs + 0.5) * res, north - (ys + 0.5) * res
    px = img[np.clip(((on - cy) / ores).astype(int), 0, op - 1), np.clip(((cx - ow) / ores).astype(int), 0, op - 1)]
    features = np.r_[profile, top / 40, np.sqrt(crown.sum()) * res / top, px.mean(0), px.std(0)]
    gt = xyz(laspy.read(os.path.join(s, "gt.las")))
    return features, band_shares(gt[:, 2], top), r["species"], top


def band_shares(z, top):
    return np.bincount(np.clip((z / top * BANDS).astype(int), 0, BANDS - 1), minlength=BANDS) / len(z)


def heights(data, d):
    ratios = {}
    for p in clouds(d):
        _, truth, species, top = crown_inputs(data, int(os.path.basename(p)[:-4]))
        ratio = np.log(band_shares(xyz(laspy.read(p))[:, 2], top) + 0.005) - np.log(truth + 0.005)
        ratios.setdefault("all", []).append(ratio)
        ratios.setdefault(species, []).append(ratio)
    print("log(cloud share / truth share) per tenth of the crown's top, bottom to top (mean over trees)")
    for k in ["all"] + sorted(k for k in ratios if k != "all"):
        v = np.array(ratios[k])
        print(f"{k:14s} {len(v):4d}  " + " ".join(f"{x:+.2f}" for x in v.mean(0)) + f"   mean |.| {np.abs(v).mean():.3f}")


def reshare(data, d, out, how):
    names = [os.path.basename(p) for p in clouds(d)]
    tests = [int(n[:-4]) for n in names]
    rows = [crown_inputs(data, i) for i in tests]
    if how == "truth":
        predicted = [r[1] for r in rows]
    else:
        train = [crown_inputs(data, i) for i in range(min(tests))]
        F, S = np.array([t[0] for t in train]), np.array([t[1] for t in train])
        if how == "species":
            mean = {sp: S[[t[2] == sp for t in train]].mean(0) for sp in {t[2] for t in train}}
            predicted = [mean.get(r[2], S.mean(0)) for r in rows]
        else:
            mu, sd = F.mean(0), F.std(0) + 1e-6
            A = (F - mu) / sd
            predicted = [S[np.argsort(((A - (r[0] - mu) / sd) ** 2).sum(1))[:15]].mean(0) for r in rows]
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(0)
    errors = []
    for name, r, pred in zip(names, rows, predicted):
        las = laspy.read(os.path.join(d, name))
        band = np.clip((las.z / r[3] * BANDS).astype(int), 0, BANDS - 1)
        have = np.bincount(band, minlength=BANDS) / len(band)
        keep = rng.random(len(band)) < np.minimum(1, pred / np.maximum(have, 1e-9))[band]
        las.points = las.points[keep]
        las.write(os.path.join(out, name))
        errors.append(np.abs(pred - r[1]).mean())
    print(f"{len(names)} clouds resampled; mean |predicted − true share| {np.mean(errors):.4f}")


def smoothed(anchors, values, at, radius):
    """`values` at `anchors` averaged at the points `at` with a Gaussian of σ = radius / 2,
    cut at `radius`, and which points had an anchor within it (the others get zero)."""
    import scipy.sparse as sp
    from scipy.spatial import cKDTree
    m = cKDTree(at).sparse_distance_matrix(cKDTree(anchors), radius, output_type="coo_matrix")
    sigma = radius / 2
    w = sp.coo_matrix((np.exp(-m.data ** 2 / (2 * sigma * sigma)), (m.row, m.col)),
                      shape=(len(at), len(anchors))).tocsr()
    total = np.asarray(w.sum(1))
    return (w @ values) / np.maximum(total, 1e-12), total[:, 0] > 0


def skin(gt, pts, cell=1.0, depth=1.0):
    """Which of `pts` lie within `depth` metres under the highest truth point of their
    `cell`-metre column, or in a column the truth leaves empty: what a height model of the
    truth would see."""
    key = lambda p: [tuple(c) for c in np.floor(p[:, :2] / cell).astype(np.int64)]
    top = {}
    for k, z in zip(key(gt), gt[:, 2]):
        top[k] = max(top.get(k, -np.inf), z)
    return np.array([z >= top.get(k, -np.inf) - depth for k, z in zip(key(pts), pts[:, 2])])


def offsets(data, d, out, radius, donor, part="all"):
    """Each cloud of `d` moved by its nearest-truth offsets smoothed over `radius` metres:
    its own tree's, or the mean field of its species' five nearest in height (`donor`)."""
    import json
    from scipy.spatial import cKDTree
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(0)
    field = {}
    for p in clouds(d):
        name = os.path.basename(p)[:-4]
        las = laspy.read(p)
        pts = xyz(las)
        gt = xyz(laspy.read(os.path.join(data, "samples", name, "gt.las")))
        near = gt[cKDTree(gt).query(pts)[1]] - pts
        a = rng.choice(len(pts), min(len(pts), 800), replace=False)
        species = json.load(open(os.path.join(data, "samples", name, "tree.json")))["species"]
        in_skin = skin(gt, pts) if part in ("skin", "inner") else None
        field[name] = (pts[a], near[a], float(gt[:, 2].max()), species, las, pts, in_skin)
    moved, lonely, shares = [], 0, []
    for name, (anchors, values, top, species, las, pts, in_skin) in field.items():
        if donor == "own":
            shift = smoothed(anchors, values, pts, radius)[0]
        else:
            others = sorted((m for m in field if m != name and field[m][3] == species),
                            key=lambda m: abs(field[m][2] - top))[:5]
            lonely += not others
            shift, covered = np.zeros_like(pts), np.zeros(len(pts))
            for m in others:  # the donor's field at this cloud's points in the donor's metres
                f = field[m][2] / top
                donated, hit = smoothed(field[m][0], field[m][1], pts * f, radius * f)
                shift += donated / f
                covered += hit
            shift /= np.maximum(covered, 1)[:, None]
        if part == "z":
            shift[:, :2] = 0
        elif part == "xy":
            shift[:, 2] = 0
        elif part != "all":
            if part in ("upper", "lower"):
                inside = (pts[:, 2] >= 0.5 * top) == (part == "upper")
            else:
                inside = in_skin == (part == "skin")
            shift[~inside] = 0
            shares.append(inside.mean())
        moved.append(np.median(np.linalg.norm(shift, axis=1)))
        q = pts + shift
        las.x, las.y, las.z = q[:, 0], q[:, 1], q[:, 2]
        las.write(os.path.join(out, name + ".las"))
    print(f"{len(field)} clouds moved, median shift {np.median(moved):.3f} m"
          + (f"; {lonely} with no other cloud of their species, not moved" if donor == "species" else "")
          + (f"; {100 * np.median(shares):.1f} % of a cloud's points in the part (median)" if shares else ""))


def taken(path, data=None):
    """Which test tree COV takes each cloud for (eval --csv's nearest_index); with DATA, how
    the trees taken for another differ from it in crown base and diameter (tree.json)."""
    import collections
    import csv
    import json
    import statistics
    rows = list(csv.DictReader(open(path)))
    by = {r["index"]: r for r in rows}
    n = len(rows)
    miss = [r for r in rows if r["nearest_index"] != r["index"]]
    claimed = {r["nearest_index"] for r in rows}
    own = {r["index"] for r in rows if r["nearest_index"] == r["index"]}
    print(f"{n} clouds: {n - len(miss)} ({100 * (n - len(miss)) / n:.1f} %) taken for their own tree; "
          f"COV {100 * len(claimed) / n:.1f} %")
    if miss:
        same = sum(by[r["nearest_index"]]["species"] == r["species"] for r in miss)
        ratio = sorted(float(by[r["nearest_index"]]["height_m"]) / float(r["height_m"]) for r in miss)
        print(f"the other {len(miss)}: {same} ({100 * same / len(miss):.0f} %) for a tree of their species; "
              f"height of that tree over their own: median {statistics.median(ratio):.3f}, "
              f"10th–90th percentile {ratio[len(ratio) // 10]:.3f}–{ratio[9 * len(ratio) // 10]:.3f}")
        onto_own = sum(r["nearest_index"] in own for r in miss)
        gained = len({r["nearest_index"] for r in miss} - own)
        most = max(collections.Counter(r["nearest_index"] for r in rows).values())
        print(f"of them {onto_own} on trees their own cloud takes too, {len(miss) - onto_own} on "
              f"{gained} trees their own cloud misses; COV = {len(own)} own + {gained} = {len(own) + gained}; "
              f"the most clouds on one tree: {most}")
        if data:
            def rec(i):
                return json.load(open(os.path.join(data, "samples", f"{int(i):05d}", "tree.json")))
            base, diam = [], []
            for r in miss:
                a, b = rec(r["index"]), rec(r["nearest_index"])
                base.append((b["crown_base_m"] - a["crown_base_m"]) / a["height_m"])
                diam.append(b["crown_diameter_m"] / a["crown_diameter_m"])
            print(f"the tree taken against the cloud's own: crown base higher by "
                  f"{statistics.median(base):+.3f} of the height (median), crown diameter × "
                  f"{statistics.median(diam):.3f}")
    print("species: trees, taken for their own tree, covered")
    for sp in sorted({r["species"] for r in rows}):
        g = [r for r in rows if r["species"] == sp]
        own_sp = sum(r["nearest_index"] == r["index"] for r in g)
        cov = sum(r["index"] in claimed for r in g)
        print(f"  {sp:14s} {len(g):4d} {100 * own_sp / len(g):5.1f} % {100 * cov / len(g):5.1f} %")


def feet(data, d, before=None):
    """Where each cloud ends below: its lowest point over its truth's, the clouds ending more
    than 0.5 / 1 m over it, the points in the lowest fifth of the truth's height (cloud and
    truth), and the colour of the trunk (the points within 0.6 m of the apex's vertical in
    the lowest 15 %: cloud, truth). With BEFORE (the same trees' clouds of another run): for
    the trees whose BEFORE cloud ended more than 0.5 m up, how far the mean of this cloud's
    lowest half metre lies from the truth's (median, 90th percentile)."""
    import json
    gaps, low, trunk, foot = [], [], [], []
    for path in clouds(d):
        name = os.path.basename(path)
        sample = os.path.join(data, "samples", name[:-4])
        gt, gt_rgb = las_points(os.path.join(sample, "gt.las"))
        pts, rgb = las_points(path)
        apex = np.array(json.load(open(os.path.join(sample, "tree.json")))["apex"][:2])
        ground, top = gt[:, 2].min(), gt[:, 2].max()
        gaps.append(pts[:, 2].min() - ground)
        low.append(((pts[:, 2] < ground + 0.2 * (top - ground)).mean(), (gt[:, 2] < ground + 0.2 * (top - ground)).mean()))
        for p, c, acc in [(pts, rgb, 0), (gt, gt_rgb, 1)]:
            m = (p[:, 2] < ground + 0.15 * (top - ground)) & (np.hypot(*(p[:, :2] - apex).T) < 0.6)
            if m.any():
                trunk.append((acc, c[m].mean(0)))
        if before:
            prior = las_points(os.path.join(before, name))[0]
            if prior[:, 2].min() - ground > 0.5:
                g, c = gt[gt[:, 2] < ground + 0.5], pts[pts[:, 2] < pts[:, 2].min() + 0.5]
                foot.append(np.hypot(*(c[:, :2].mean(0) - g[:, :2].mean(0))))
    gaps, low = np.array(gaps), np.array(low)
    print(f"{len(gaps)} clouds: lowest point over the truth's, median {np.median(gaps):.2f} m; "
          f"over 0.5 m {int((gaps > 0.5).sum())}, over 1 m {int((gaps > 1).sum())}")
    print(f"points in the lowest fifth of the height: cloud {100 * low[:, 0].mean():.1f} %, truth {100 * low[:, 1].mean():.1f} %")
    for who, k in [("cloud", 0), ("truth", 1)]:
        c = [v for a, v in trunk if a == k]
        if c:
            print(f"trunk colour ({who}, mean RGB of {len(c)} trees): {tuple(int(round(v)) for v in np.mean(c, 0))}")
    if foot:
        print(f"{len(foot)} trees that ended over 0.5 m up in {before}: this cloud's foot from the truth's, "
              f"median {np.median(foot):.2f} m, 90th percentile {np.quantile(foot, 0.9):.2f} m")


def trunk_band(data, name):
    """The truth's bark points, the height band of its bare trunk (from its lowest point to
    0.25 m under its lowest foliage, the generator's bark flag in user data 1) and the bark
    points' colours, or None under 1 m."""
    path = os.path.join(data, "samples", name[:-4], "gt.las")
    gt, rgb = las_points(path)
    bark = np.asarray(laspy.read(path).user_data) == 1
    if bark.all() or not bark.any():
        return None
    low, high = gt[:, 2].min(), gt[~bark, 2].min() - 0.25
    return (gt[bark], low, high, rgb[bark]) if high - low >= 1.0 else None


def trunk_slices(pts, low, high, reach=1.5, step=0.5):
    """Per 0.5 m slice of [low, high) of the points within REACH of the vertical through the
    origin (the trunk's foot): height, centre (median x, y) and half-width (median distance
    from the centre); slices with fewer than 3 points left out."""
    out = []
    near = pts[np.hypot(pts[:, 0], pts[:, 1]) < reach]
    for z in np.arange(low, high - 1e-6, step):
        s = near[(near[:, 2] >= z) & (near[:, 2] < min(z + step, high))]
        if len(s) >= 3:
            c = np.median(s[:, :2], 0)
            out.append((z + step / 2, c, np.median(np.hypot(*(s[:, :2] - c).T))))
    return out


def wobble(slices):
    """RMS horizontal distance of the slice centres from their least-squares straight axis."""
    if len(slices) < 3:
        return np.nan
    z = np.array([s[0] for s in slices])
    c = np.array([s[1] for s in slices])
    a = np.stack([z, np.ones_like(z)], 1)
    fit = a @ np.linalg.lstsq(a, c, rcond=None)[0]
    return float(np.sqrt((np.sum((c - fit) ** 2, 1)).mean()))


def trunk(data, d):
    import json
    rows, colours = [], {}
    for path in clouds(d):
        name = os.path.basename(path)
        band = trunk_band(data, name)
        if band is None:
            continue
        bark, low, high, bark_rgb = band
        pts, rgb = las_points(path)
        t, c = trunk_slices(bark, low, high), trunk_slices(pts, low, high)
        if not t or not c:
            continue
        # The band's colour: the truth's bark in it, the cloud's points in it near the foot.
        near = (pts[:, 2] >= low) & (pts[:, 2] < high) & (np.hypot(pts[:, 0], pts[:, 1]) < 1.5)
        with open(os.path.join(data, "samples", name[:-4], "tree.json")) as f:
            species = json.load(f)["species"]
        colours.setdefault(species, []).append((bark_rgb[bark[:, 2] < high].mean(0), rgb[near].mean(0)))
        tc = {round(z, 3): cc for z, cc, _ in t}
        apart = [np.hypot(*(cc - tc[round(z, 3)])) for z, cc, _ in c if round(z, 3) in tc]
        rows.append((np.median([w for *_, w in t]), np.median([w for *_, w in c]),
                     wobble(t), wobble(c), np.median(apart) if apart else np.nan))
    r = np.array(rows)
    print(f"{len(r)} clouds with a bare trunk of 1 m or more under the crown (medians over them):")
    if not rows:
        return
    print(f"half-width: truth {np.median(r[:, 0]):.3f} m, cloud {np.median(r[:, 1]):.3f} m, "
          f"cloud / truth {np.median(r[:, 1] / r[:, 0]):.2f}")
    med = lambda v: f"{np.nanmedian(v):.3f} m" if np.isfinite(v).any() else "— (no trunk of 3 slices)"
    print(f"slice centres off a straight axis (RMS): truth {med(r[:, 2])}, cloud {med(r[:, 3])}")
    print(f"cloud's slice centres from the truth's: {np.nanmedian(r[:, 4]):.3f} m")
    print("the bare trunk's mean colour by species (RGB): truth / cloud")
    for sp, v in sorted(colours.items()):
        rgb = lambda k: tuple(int(round(x)) for x in np.mean([p[k] for p in v], 0))
        print(f"  {sp:14} {len(v):4}  {rgb(0)} / {rgb(1)}")


def foot(data, first=0):
    import json
    by = {}
    for sample in sorted(glob.glob(os.path.join(data, "samples", "*"))):
        name = os.path.basename(sample)
        if int(name) < first or (band := trunk_band(data, name + ".las")) is None:
            continue
        t = trunk_slices(*band[:3])
        if not t:
            continue
        with open(os.path.join(sample, "tree.json")) as f:
            rec = json.load(f)
        centre = xyz(laspy.read(os.path.join(sample, "dsm_points.las")))[:, :2].mean(0)
        d = [np.hypot(*(np.array(c) - t[0][1])) for c in (rec["apex"][:2], centre)]
        by.setdefault(rec["species"], []).append(d)
    every = np.array([d for v in by.values() for d in v])
    print(f"{len(every)} samples with a bare trunk: the trunk's foot from the apex / from the crown's centre, metres")
    if not len(every):
        return
    print(f"median {np.median(every[:, 0]):.3f} / {np.median(every[:, 1]):.3f}, "
          f"90th percentile {np.quantile(every[:, 0], 0.9):.3f} / {np.quantile(every[:, 1], 0.9):.3f}")
    for sp, v in sorted(by.items()):
        v = np.array(v)
        print(f"  {sp:14} {len(v):4}  median {np.median(v[:, 0]):.2f} / {np.median(v[:, 1]):.2f}")


def crown_base(pts, slice_m=0.5, trunk_m=1.0, share=0.01):
    """`quality::crown_base`: from the ground up, each SLICE_M slice whose points lie, three
    in four, within TRUNK_M of their median and that holds at most SHARE of the points (or
    that is empty) is bare trunk; the crown starts at the first that is not (0 for a crown
    down to the ground)."""
    top = max(float(pts[:, 2].max()), 0.0) if len(pts) else 0.0
    last = max(int(np.ceil(top / slice_m)) - 1, 0)
    which = np.minimum((np.maximum(pts[:, 2], 0.0) / slice_m).astype(int), last)
    for s in range(last + 1):
        sl = pts[which == s, :2]
        if not len(sl):
            continue
        d = np.sort(np.hypot(*(sl - np.median(sl, 0)).T))
        # The rule's "three in four": the ⌈3n/4⌉-th smallest distance.
        if len(d) > share * len(pts) or d[max(-(-3 * len(d) // 4) - 1, 0)] > trunk_m:
            return s * slice_m
    return top


def bases(data, d):
    import json
    by = {}
    for path in clouds(d):
        name = os.path.basename(path)[:-4]
        sample = os.path.join(data, "samples", name)
        gt_path = os.path.join(sample, "gt.las")
        gt = xyz(laspy.read(gt_path))
        foliage = np.asarray(laspy.read(gt_path).user_data) != 1
        if not foliage.any():
            continue
        with open(os.path.join(sample, "tree.json")) as f:
            species = json.load(f)["species"]
        truth, rule = float(gt[foliage, 2].min()), crown_base(gt)
        cloud = crown_base(xyz(laspy.read(path)))
        by.setdefault(species, []).append((truth, rule, cloud))
    every = np.array([r for v in by.values() for r in v])
    if not len(every):
        print("no clouds")
        return
    print(f"{len(every)} clouds; where the crown starts, metres above the ground (medians): "
          "the truth's lowest foliage / the rule on the truth / the rule on the cloud / cloud − truth's rule")
    row = lambda v: (f"{np.median(v[:, 0]):6.2f} {np.median(v[:, 1]):6.2f} {np.median(v[:, 2]):6.2f} "
                     f"{np.median(v[:, 2] - v[:, 1]):+6.2f}")
    print(f"  {'all':14} {len(every):4}  {row(every)}")
    for sp, v in sorted(by.items()):
        print(f"  {sp:14} {len(v):4}  {row(np.array(v))}")


def main(argv):
    if len(argv) == 3 and argv[0] == "stats":
        stats(argv[1], argv[2])
    elif len(argv) in (3, 4) and argv[0] == "errors":
        errors(argv[1], argv[2], *(float(a) for a in argv[3:]))
    elif len(argv) == 4 and argv[0] in ("widen", "thin"):
        f = float(argv[3])
        rewrite(argv[1], argv[2], (lambda l: widen(l, f)) if argv[0] == "widen" else (lambda l: thin(l, f)))
    elif len(argv) >= 4 and argv[0] == "sheet":
        sheet(argv[1], argv[2], argv[3:])
    elif len(argv) >= 4 and argv[0] == "trunks":
        trunks(argv[1], argv[2], argv[3:])
    elif len(argv) == 2 and argv[0] == "grids":
        grids(argv[1])
    elif len(argv) == 3 and argv[0] == "shadows":
        shadows(argv[1], argv[2])
    elif len(argv) >= 5 and argv[0] == "slices":
        sheet(argv[1], argv[2], argv[4:], slab=float(argv[3]))
    elif len(argv) == 6 and argv[0] == "swap" and argv[5] in ("upper", "lower", "lower-other"):
        swap(argv[1], argv[2], argv[3], float(argv[4]), argv[5])
    elif len(argv) in (2, 3) and argv[0] == "taken":
        taken(*argv[1:])
    elif len(argv) == 3 and argv[0] == "heights":
        heights(argv[1], argv[2])
    elif len(argv) == 5 and argv[0] == "reshare" and argv[4] in ("truth", "species", "knn"):
        reshare(*argv[1:])
    elif (len(argv) in (6, 7) and argv[0] == "offsets" and float(argv[4]) > 0
          and argv[5] in ("own", "species")
          and (argv[6:] or ["all"])[0] in ("all", "z", "xy", "upper", "lower", "skin", "inner")):
        offsets(argv[1], argv[2], argv[3], float(argv[4]), *argv[5:])
    elif len(argv) in (2, 3) and argv[0] == "foot":
        foot(argv[1], *(int(a) for a in argv[2:]))
    elif len(argv) == 3 and argv[0] == "trunk":
        trunk(argv[1], argv[2])
    elif len(argv) == 3 and argv[0] == "bases":
        bases(argv[1], argv[2])
    elif len(argv) in (3, 4) and argv[0] == "feet":
        feet(*argv[1:])
    elif 4 <= len(argv) <= 6 and argv[0] == "oracle":
        oracle(argv[1], argv[2], float(argv[3]), *(int(a) for a in argv[4:]))
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
