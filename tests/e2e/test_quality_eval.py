"""`treeon quality-eval`: a real survey's trees reconstructed and checked against their own
inputs; the CSV read back with the csv module, the contact sheet with Pillow."""

import csv
import os
import re
import subprocess
import sys

import laspy
import numpy as np
from PIL import Image

from conftest import BIN, ROOT, paint_lidar_orthophoto
from test_network import TRAIN
from test_config import real_data


def test_kootenay_trees_are_measured_and_drawn(tmp_path):
    root = real_data() / "kootenay"
    out = tmp_path / "q"
    env = dict(os.environ, TREEON_LOG="warn")
    p = subprocess.run(
        [str(BIN), "quality-eval", "--orthophoto", str(root / "kootenayOrtho.tif"),
         "--chm", str(root / "kootenayCHM.tif"), "--max-crown-radius", "6",
         "--out", str(out), "--sheet", "4"],
        capture_output=True, text=True, timeout=900, env=env,
    )
    assert p.returncode == 0, p.stderr
    assert "| all |" in p.stdout and "standin-geometric" in p.stdout, p.stdout
    rows = list(csv.DictReader((out / "trees.csv").open()))
    assert len(rows) >= 20, len(rows)
    for r in rows:
        assert 0.0 <= float(r["top_iou"]) <= 1.0
        assert 0.0 <= float(r["above_share"]) <= 1.0
        assert int(r["points"]) > 0 and float(r["height_m"]) > 0
    # The stand-in lifts its crown from the CHM: it covers the crown from above, and its
    # top follows the measured surface.
    ious = sorted(float(r["top_iou"]) for r in rows)
    assert ious[len(ious) // 2] > 0.5, ious
    gaps = sorted(float(r["top_depth_m"]) for r in rows)
    assert -0.5 < gaps[len(gaps) // 2] < 0.5, gaps
    # Each cloud's lowest point: none far under the ground; the summary counts the trees
    # that stand on it (lowest point ≤ 0.5 m) as the CSV does.
    bases = [float(r["base_m"]) for r in rows]
    assert min(bases) > -1.0, bases
    last = re.search(r"^\| all \|.* \| (\d+) of (\d+) \(\d+ %\) \| (-?[0-9.]+) m \|$",
                     (out / "summary.md").read_text(), re.M)
    assert last, (out / "summary.md").read_text()
    # (The CSV rounds to centimetres: a base within 5 mm of 0.5 m may count either way.)
    standing, n = int(last.group(1)), int(last.group(2))
    assert n == len(rows) and sum(b < 0.495 for b in bases) <= standing <= sum(b <= 0.505 for b in bases)
    bases.sort()
    middle = bases[len(bases) // 2] if len(bases) % 2 else (bases[len(bases) // 2 - 1] + bases[len(bases) // 2]) / 2
    assert abs(float(last.group(3)) - middle) <= 0.011, (last.group(0), middle)
    # The crowns' shape in the height model: full width low down, narrowing to the top
    # (kootenay's trees are conifers).
    summary = (out / "summary.md").read_text()
    # The crown alone, above its bare trunk: the summary counts the CSV's narrowing crowns
    # (the CSV rounds the slopes to 4 decimals).
    line = next(l for l in summary.splitlines() if l.startswith("| all | ") and " of " in l)
    cells = [c.strip() for c in line.split("|")[1:-1]]
    k, n = re.fullmatch(r"(\d+) of (\d+) \(\d+ %\)", cells[6]).groups()
    slopes = [float(r["crown_slope"]) for r in rows]
    assert int(n) == len(rows)
    assert sum(s < -5e-5 for s in slopes) <= int(k) <= sum(s <= 5e-5 for s in slopes), (cells, slopes)
    m = re.search(r"\| all \| ((?:[0-9.]+ ){9}[0-9.]+) \|", summary)
    assert m, summary
    profile = [float(v) for v in m.group(1).split()]
    assert profile[0] == 1.0 and profile[-1] < 0.6 and profile == sorted(profile, reverse=True)
    sheet = Image.open(out / "contact-sheet.png")
    # Three 200 px panels with 6 px gaps, one row per tree.
    assert sheet.size == (3 * 200 + 4 * 6, 4 * 206 + 6), sheet.size
    # Not blank: the panels hold the orthophoto and coloured points.
    colours = sheet.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colours is not None and len(colours) > 500
    # --sheet-trees draws the trees it names, in its order: the default sheet's first tree
    # (the tallest isolated one) as the second row, pixel for pixel.
    first = max((r for r in rows if r["isolated"] == "true"), key=lambda r: float(r["height_m"]))
    other = next(r for r in rows if r["id"] != first["id"])
    picked = tmp_path / "picked"
    p = subprocess.run(
        [str(BIN), "quality-eval", "--orthophoto", str(root / "kootenayOrtho.tif"),
         "--chm", str(root / "kootenayCHM.tif"), "--max-crown-radius", "6",
         "--out", str(picked), "--sheet-trees", f"{other['id']},{first['id']}",
         "--save-clouds", str(tmp_path / "clouds")],
        capture_output=True, text=True, timeout=900, env=env,
    )
    assert p.returncode == 0, p.stderr
    two = Image.open(picked / "contact-sheet.png").convert("RGB")
    assert two.size == (3 * 200 + 4 * 6, 2 * 206 + 6), two.size
    row = lambda img, k: img.crop((0, 6 + k * 206, img.size[0], 6 + k * 206 + 200)).tobytes()
    assert row(two, 1) == row(sheet.convert("RGB"), 0)
    assert row(two, 0) != row(two, 1)
    # --save-clouds: every tree's cloud as <id>.las, read back with laspy: the CSV's point
    # count, coloured, in the tree's own frame (the crown about the origin, z from the ground).
    saved = sorted(p.stem for p in (tmp_path / "clouds").glob("*.las"))
    assert saved == sorted(r["id"] for r in rows), (len(saved), len(rows))
    las = laspy.read(tmp_path / "clouds" / f"{first['id']}.las")
    assert len(las.points) == int(first["points"])
    assert int(las.red.max()) > 0 and int(las.green.max()) > 0
    x, y, z = (np.asarray(v) for v in (las.x, las.y, las.z))
    d = float(first["crown_diameter_m"])
    assert abs(x.mean()) < d and abs(y.mean()) < d, (x.mean(), y.mean(), d)
    assert -0.6 < z.min() and z.max() <= float(first["height_m"]) + 1.0, (z.min(), z.max())
    # An id that is no tree's is refused, naming it.
    p = subprocess.run(
        [str(BIN), "quality-eval", "--orthophoto", str(root / "kootenayOrtho.tif"),
         "--chm", str(root / "kootenayCHM.tif"), "--max-crown-radius", "6",
         "--out", str(tmp_path / "none"), "--sheet-trees", "999999999"],
        capture_output=True, text=True, timeout=900, env=env,
    )
    assert p.returncode != 0 and "999999999" in p.stderr, p.stderr
    # A dataset with no tree is refused clearly.
    bad = subprocess.run(
        [str(BIN), "quality-eval", "--orthophoto", str(root / "kootenayOrtho.tif"),
         "--chm", str(root / "missing.tif"), "--out", str(tmp_path / "bad")],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert bad.returncode != 0 and "missing.tif" in bad.stderr, bad.stderr


def test_real_epochs_scores_each_kept_epoch(tmp_path):
    """trainer/scripts/real_epochs.py: each epoch of a `fit --keep-epochs` run on kootenay,
    its medians the same as quality-eval's own summary of that epoch."""
    root = real_data()
    run = tmp_path / "run"
    for epoch, seed in [("001", 1), ("002", 2)]:
        p = subprocess.run([str(TRAIN), "init-model", "--preset", "tiny-local", "--seed", str(seed),
                            "--out", str(run / "epochs" / epoch)], capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
    out = tmp_path / "scores"
    p = subprocess.run(
        [sys.executable, str(ROOT / "trainer" / "scripts" / "real_epochs.py"), str(run), "--bin", str(BIN),
         "--real", str(root), "--out", str(out)],
        capture_output=True, text=True, timeout=1800, env=dict(os.environ, TREEON_LOG="warn"),
    )
    assert p.returncode == 0, p.stderr
    rows = [line for line in (out / "epochs.md").read_text().splitlines() if re.match(r"\| \d+ \|", line)]
    assert [r.split("|")[1].strip() for r in rows] == ["1", "2"], rows
    for epoch, row in zip(["001", "002"], rows):
        cells = [c.strip() for c in row.split("|")[1:-1]]
        assert cells[1] == "—"  # no log.csv: no validation loss
        summary = (out / epoch / "summary.md").read_text()
        m = re.search(r"\| all \| (\d+) \| ([0-9.]+) \| ([0-9.]+) % \|", summary)
        iso = re.search(r"\| isolated \| (\d+) \| ([0-9.]+) \|", summary)
        assert m and iso, summary

        def value_and_n(cell):
            v, n = re.fullmatch(r"([0-9.]+) \((\d+)\)", cell).groups()
            return float(v), n

        # quality-eval's own figures (its summary rounds to 3 decimals, the CSV to 4).
        for cell, found in [(cells[2], m), (cells[3], iso)]:
            v, n = value_and_n(cell)
            assert n == found.group(1) and abs(v - float(found.group(2))) <= 0.0011, (cells, summary)
        assert abs(float(cells[4].rstrip(" %")) - float(m.group(3))) <= 0.011, (cells, summary)
    # A second call reads the stored scores instead of running quality-eval again.
    again = subprocess.run(
        [sys.executable, str(ROOT / "trainer" / "scripts" / "real_epochs.py"), str(run), "--bin", "/nonexistent",
         "--real", str(root), "--out", str(out)],
        capture_output=True, text=True, timeout=60,
    )
    assert again.returncode == 0 and again.stdout.splitlines()[-2:] == rows, again.stderr
    # Another spread is another setting: scored again, under its own stamp; a bad one is
    # refused by quality-eval with the form it takes.
    script = [sys.executable, str(ROOT / "trainer" / "scripts" / "real_epochs.py"), str(run), "--bin", str(BIN),
              "--real", str(root), "--out", str(out), "--epochs", "1"]
    plain = subprocess.run(script + ["--spread", "0"], capture_output=True, text=True, timeout=1800,
                           env=dict(os.environ, TREEON_LOG="warn"))
    assert plain.returncode == 0, plain.stderr
    assert (out / "001" / "weights.sha256").read_text().endswith(" spread 0")
    assert "--spread 0" in (out / "epochs.md").read_text()
    bad = subprocess.run(script + ["--spread", "48,2"], capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "--spread takes CELLS,MIN_P" in bad.stderr, bad.stderr


def test_a_coloured_survey_is_painted_and_each_crown_checked_against_its_lidar(tmp_path):
    """trainer/scripts/lidar_orthophoto.py paints pycrown's coloured LiDAR into an
    orthophoto (read back with GDAL: its grid, its CRS, and each pixel the colour of its
    highest point, recomputed here from the points with laspy), and `quality-eval --lidar`
    compares each crown's cloud with the survey's points in it."""
    import json

    import laspy
    import numpy as np

    root = real_data() / "pycrown"
    ortho = paint_lidar_orthophoto(root / "POINTS.laz", tmp_path / "ortho.tif")
    info = json.loads(subprocess.run(["gdalinfo", "-json", str(ortho)], capture_output=True,
                                     text=True, check=True).stdout)
    assert "2193" in info["coordinateSystem"]["wkt"].split("ID[")[-1]
    x0, dx, _, y0, _, dy = info["geoTransform"]
    assert (dx, dy) == (0.5, -0.5) and x0 % 0.5 == 0 and y0 % 0.5 == 0
    las = laspy.read(root / "POINTS.laz")
    x, y, z = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)
    cols, rows = info["size"]
    assert x0 <= x.min() and x.max() <= x0 + cols * dx and y0 + rows * dy <= y.min() and y.max() <= y0
    png = tmp_path / "ortho.png"
    subprocess.run(["gdal_translate", "-q", "-of", "PNG", str(ortho), str(png)], check=True)
    image = np.asarray(Image.open(png).convert("RGB"))
    # Each pixel's highest point, computed independently: every 97th point's pixel.
    c = np.clip(((x - x0) / dx).astype(int), 0, cols - 1)
    r = np.clip(((y0 - y) / -dy).astype(int), 0, rows - 1)
    rgb = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], axis=1)
    checked = 0
    for i in range(0, len(x), 97):
        same = (c == c[i]) & (r == r[i])
        top = np.flatnonzero(same)[np.argmax(z[same])]
        if (z[same] == z[top]).sum() > 1:
            continue  # a tie: either point's colour is right
        assert tuple(image[r[i], c[i]]) == tuple(np.clip(rgb[top], 1, 255)), (i, image[r[i], c[i]], rgb[top])
        checked += 1
    assert checked > 3000, checked
    # Each crown against its survey points, with the geometric stand-in (it lifts its crown
    # from the CHM, so it reaches the survey's top and covers most of its points).
    out = tmp_path / "q"
    q = subprocess.run(
        [str(BIN), "quality-eval", "--orthophoto", str(ortho), "--chm", str(root / "CHM.tif"),
         "--max-crown-radius", "8", "--lidar", str(root / "POINTS.laz"), "--out", str(out), "--sheet", "3"],
        capture_output=True, text=True, timeout=1800, env=dict(os.environ, TREEON_LOG="warn"),
    )
    assert q.returncode == 0, q.stderr
    assert "Against the airborne survey" in q.stdout, q.stdout
    trees = list(csv.DictReader((out / "trees.csv").open()))
    assert len(trees) > 100, len(trees)
    surveyed = [t for t in trees if int(t["lidar_points"]) > 0]
    assert len(surveyed) > 0.9 * len(trees)
    # No point is counted twice: the crowns' survey points are at most the survey's above
    # the lowest floor (half the lowest tree).
    floor = 0.5 * min(float(t["height_m"]) for t in trees)
    assert sum(int(t["lidar_points"]) for t in trees) <= (z >= floor).sum()
    tops = sorted(abs(float(t["lidar_top_m"])) for t in surveyed)
    assert tops[len(tops) // 2] < 1.0, tops[len(tops) // 2]
    covers = sorted(float(t["lidar_cover"]) for t in surveyed)
    assert covers[len(covers) // 2] > 0.5 and all(0.0 <= v <= 1.0 for v in covers)
    assert all(-1.0 <= float(t["lidar_profile_r"]) <= 1.0 for t in surveyed)
    # Four panels now: orthophoto, the cloud's side view, the survey's, the top view.
    assert Image.open(out / "contact-sheet.png").size == (4 * 200 + 5 * 6, 3 * 206 + 6)
    # A missing survey, or a floor outside [0, 1), is refused before any reconstruction.
    base = [str(BIN), "quality-eval", "--orthophoto", str(ortho), "--chm", str(root / "CHM.tif"),
            "--out", str(tmp_path / "bad")]
    missing = subprocess.run(base + ["--lidar", str(root / "missing.laz")], capture_output=True,
                             text=True, timeout=120)
    assert missing.returncode != 0 and "missing.laz" in missing.stderr, missing.stderr
    floor = subprocess.run(base + ["--lidar", str(root / "POINTS.laz"), "--lidar-floor", "1.5"],
                           capture_output=True, text=True, timeout=120)
    assert floor.returncode != 0 and "--lidar-floor" in floor.stderr, floor.stderr
    # A survey in another CRS than the rasters is refused, naming the file and both CRSs; the
    # same points named in the rasters' CRS pass that check and go on to load the network
    # (here a missing folder, so the run stops right after the check).
    from pyproj import CRS
    for epsg, refused in ((4326, "WGS 84"), (32759, "UTM zone 59S"), (2193, None)):
        las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
        las.header.add_crs(CRS.from_epsg(epsg))
        las.x, las.y, las.z = x[:1000], y[:1000], z[:1000]
        path = tmp_path / f"survey-{epsg}.las"
        las.write(path)
        p = subprocess.run(base + ["--lidar", str(path), "--model", str(tmp_path / "no-model")],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode != 0
        if refused:
            assert path.name in p.stderr and refused in p.stderr and "reproject" in p.stderr, p.stderr
        else:
            assert "no-model" in p.stderr and "reproject" not in p.stderr, p.stderr
            assert "names no CRS" not in p.stderr, p.stderr
