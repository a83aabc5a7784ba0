"""`treeon segmentation-eval`: the accuracy and speed report runs and meets the targets."""

import os
import re
import subprocess

from conftest import BIN


def test_segmentation_report(tmp_path):
    env = dict(os.environ, TREEON_LOG="warn")
    p = subprocess.run(
        [str(BIN), "segmentation-eval", "--regions", "1", "--work", str(tmp_path)],
        capture_output=True, text=True, timeout=900, env=env,
    )
    assert p.returncode == 0, p.stderr
    out = p.stdout
    row = re.search(r"\| isolated trees \| (\d+) \| (\d+) flagged \| (\d+) found \| ([0-9.]+) \| ([0-9.]+) \|", out)
    assert row, out
    precision, recall = float(row.group(4)), float(row.group(5))
    assert precision >= 0.9 and recall >= 0.9, out
    speed = re.search(r"segmentation ([0-9.]+) s/km²", out)
    assert speed and float(speed.group(1)) < 5.0, out  # debug build; the release target is 1 s
    if os.environ.get("TREEON_REAL_DATA"):
        assert "mixedconifer" in out and "pycrown" in out and "kootenay" in out
