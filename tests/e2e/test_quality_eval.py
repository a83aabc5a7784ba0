"""`treeon quality-eval`: a real survey's trees reconstructed and checked against their own
inputs; the CSV read back with the csv module, the contact sheet with Pillow."""

import csv
import os
import re
import subprocess

from PIL import Image

from conftest import BIN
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
    # The stand-in lifts its crown from the CHM: it covers the crown from above.
    ious = sorted(float(r["top_iou"]) for r in rows)
    assert ious[len(ious) // 2] > 0.5, ious
    # The crowns' shape in the height model: full width low down, narrowing to the top
    # (kootenay's trees are conifers).
    summary = (out / "summary.md").read_text()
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
    # A dataset with no tree is refused clearly.
    bad = subprocess.run(
        [str(BIN), "quality-eval", "--orthophoto", str(root / "kootenayOrtho.tif"),
         "--chm", str(root / "missing.tif"), "--out", str(tmp_path / "bad")],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert bad.returncode != 0 and "missing.tif" in bad.stderr, bad.stderr
