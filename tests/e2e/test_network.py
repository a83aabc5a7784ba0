"""Serving the network: weights from `treeon-train init-model`, loaded by `treeon serve --model`."""

import io
import json
import re
import os
import shutil
import subprocess
from pathlib import Path

import laspy
import numpy as np

from conftest import BIN, ROOT, paint_lidar_orthophoto, start_server
from test_tiles import isolated_tile
from test_config import real_data

TRAIN = Path(os.environ.get("TREEON_TRAIN_BIN", ROOT / "target" / "debug" / "treeon-train"))


def init_model(out, seed=3):
    p = subprocess.run([str(TRAIN), "init-model", "--preset", "small", "--seed", str(seed), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return p.stdout.split()[2]  # "initialised network <version> in <dir>"


def test_network_serves_tiles(demo_data, demo_region, tmp_path):
    model = tmp_path / "model"
    version = init_model(model)
    assert len(version) == 16
    assert json.loads((model / "config.json").read_text())["image_px"] == 64
    # The version is the content hash of the files written.
    import hashlib
    h = hashlib.sha256()
    cfg = (model / "config.json").read_bytes()
    h.update(len(cfg).to_bytes(8, "little"))
    h.update(cfg)
    h.update((model / "model.safetensors").read_bytes())
    assert h.hexdigest()[:16] == version
    data = tmp_path / "data"
    shutil.copytree(demo_data, data)
    s = start_server(data, args=["--model", str(model), "--backend", "cpu"])
    try:
        status, body = s.get_json("/readyz")
        assert status == 200
        # The served version: the weights' hash, then the inference settings' (8 hex digits).
        served = body["model"]["version"]
        assert body["model"]["is_network"] is True and served.startswith(version + "-"), served
        assert len(served) == len(version) + 9
        assert "cpu" in body["model"]["backend"]
        _, ds = s.get_json("/datasets")
        assert ds["datasets"][0]["model_version"] == f"treeon-network/{served}"
        _, trees = demo_region
        (z, x, y), _ = isolated_tile(trees)
        status, headers, raw = s.get(f"/trees/{z}/{x}/{y}.las")
        assert status == 200, raw[:300]
        assert headers["x-treeon-model"].startswith(f"treeon-network/{served};")
        assert "stand-in" not in headers["x-treeon-model"]
        las = laspy.read(io.BytesIO(raw))
        n_trees = int(headers["x-treeon-trees"])
        assert n_trees >= 1 and len(las.points) >= 4000 * n_trees
        assert len(np.unique(np.asarray(las.tree_id))) == n_trees
        _, _, metrics = s.get("/metrics")
        assert 'is_network="true"' in metrics.decode()
    finally:
        assert s.stop() == 0


def test_a_weights_folder_brings_its_inference_settings(demo_data, tmp_path):
    """`inference.json` beside the weights: its settings serve, under their own version;
    a bad one stops startup and names itself."""
    model = tmp_path / "model"
    weights = init_model(model)

    def served_version():
        s = start_server(tmp_path / "d", args=["--model", str(model), "--backend", "cpu"])
        try:
            status, body = s.get_json("/readyz")
            assert status == 200
            return body["model"]["version"]
        finally:
            assert s.stop() == 0

    plain = served_version()
    (model / "inference.json").write_text(json.dumps({"spread": [48, 0.3], "crown_cover": [0]}))
    own = served_version()
    assert own.startswith(weights + "-") and own != plain, (plain, own)

    # A command's flag goes over the file's setting of the same name, and the file's others
    # stay: the file's spread with --crown-cover 0 is the version of a file with both.
    def evaluated_version(*flags):
        q = subprocess.run(
            [str(BIN), "quality-eval", "--orthophoto", str(real_data() / "kootenay" / "kootenayOrtho.tif"),
             "--chm", str(real_data() / "kootenay" / "kootenayCHM.tif"), "--max-crown-radius", "6",
             "--trees", "isolated", "--sheet", "1", "--model", str(model), "--out", str(tmp_path / "q"), *flags],
            capture_output=True, text=True, timeout=900, env=dict(os.environ, TREEON_LOG="warn"))
        assert q.returncode == 0, q.stderr
        return re.search(r"model treeon-network/(\S+)", q.stdout).group(1)

    assert evaluated_version() == own
    (model / "inference.json").write_text(json.dumps({"spread": [48, 0.3]}))
    assert evaluated_version("--crown-cover", "0") == own
    assert evaluated_version() != own
    # The queries under the surface are a setting like the others.
    (model / "inference.json").write_text(
        json.dumps({"spread": [48, 0.3], "crown_cover": [0], "surface_queries": [0]}))
    none_under = evaluated_version()
    assert none_under != own
    assert evaluated_version("--surface-queries", "4096,0.5") == own
    # So is the trunk's shape.
    (model / "inference.json").write_text(json.dumps({"spread": [48, 0.3], "crown_cover": [0], "trunk": False}))
    assert evaluated_version() not in (own, none_under)
    assert evaluated_version("--trunk", "true") == own
    (model / "inference.json").write_text(json.dumps({"spread": [48]}))
    code, _, err = start_server(tmp_path / "d", args=["--model", str(model)], expect_start=False)
    assert code != 0 and "inference.json" in err and "spread takes CELLS,MIN_P" in err, err


def test_the_networks_trees_stand_on_the_ground(tmp_path):
    """Every cloud of the shipped weights reaches down to the ground on its stem's queries,
    each one's lowest point from quality-eval's CSV: kootenay's isolated crowns (young
    conifers, crowns down to the ground) and pycrown's closed forest, whose crowns start
    high on the stem. Without the stem's queries (`--stem-queries 0`, another model version)
    over a fifth of pycrown's crowns hang more than 0.5 m up."""
    import csv

    ortho = paint_lidar_orthophoto(real_data() / "pycrown" / "POINTS.laz", tmp_path / "pycrown-ortho.tif")
    surveys = {
        "kootenay": [real_data() / "kootenay" / "kootenayOrtho.tif",
                     real_data() / "kootenay" / "kootenayCHM.tif", "6", "isolated"],
        "pycrown": [ortho, real_data() / "pycrown" / "CHM.tif", "8", "all"],
    }

    def evaluated(survey, *flags):
        image, chm, radius, trees = surveys[survey]
        out = tmp_path / (survey + "".join(flags))
        q = subprocess.run(
            [str(BIN), "quality-eval", "--orthophoto", str(image), "--chm", str(chm),
             "--max-crown-radius", radius, "--trees", trees, "--sheet", "1",
             "--model", str(ROOT / "model" / "weights" / "local"), "--out", str(out), *flags],
            capture_output=True, text=True, timeout=900, env=dict(os.environ, TREEON_LOG="warn"))
        assert q.returncode == 0, q.stderr
        bases = [float(r["base_m"]) for r in csv.DictReader((out / "trees.csv").open())]
        return re.search(r"model treeon-network/(\S+)", q.stdout).group(1), bases

    version, bases = evaluated("kootenay")
    assert len(bases) >= 20 and max(bases) <= 0.5, bases
    served, standing = evaluated("pycrown")
    assert served == version and len(standing) > 100 and max(standing) <= 0.5, max(standing)
    without, floating = evaluated("pycrown", "--stem-queries", "0")
    assert without != version and len(floating) == len(standing)
    assert sum(b > 0.5 for b in floating) >= len(floating) // 5, sorted(floating)[-10:]


def test_bad_model_folder_stops_startup(demo_data, tmp_path):
    bad = tmp_path / "bad-model"
    bad.mkdir()
    (bad / "config.json").write_text("{}")
    code, out, err = start_server(tmp_path / "d", args=["--model", str(bad)], expect_start=False)
    assert code != 0 and "config.json" in err, err


def test_onnx_export_runs_in_onnxruntime(tmp_path):
    """The exported file passes onnx's full checker (with shape inference) and runs in
    onnxruntime with dynamic batch and query counts, giving finite logits and colours in [0, 1]."""
    import onnx
    import onnxruntime as ort

    model = tmp_path / "model"
    init_model(model)
    out = tmp_path / "treeon.onnx"
    p = subprocess.run([str(TRAIN), "export-onnx", "--weights", str(model), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    m = onnx.load(str(out))
    onnx.checker.check_model(m, full_check=True)
    assert [i.name for i in m.graph.input] == ["image", "dsm", "queries"]
    assert [o.name for o in m.graph.output] == ["coarse", "logits", "colours"]
    cfg = json.loads((model / "config.json").read_text())
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    for batch, queries in [(1, 50), (3, 777)]:
        feeds = {
            "image": rng.random((batch, 3, cfg["image_px"], cfg["image_px"]), dtype=np.float32),
            "dsm": rng.random((batch, cfg["dsm_points"], 3), dtype=np.float32),
            "queries": rng.random((batch, queries, 3), dtype=np.float32),
        }
        coarse, logits, colours = sess.run(None, feeds)
        assert coarse.shape == logits.shape == (batch, queries)
        assert colours.shape == (batch, queries, 3)
        assert np.isfinite(logits).all() and (colours >= 0).all() and (colours <= 1).all()
        assert not np.allclose(coarse, logits)  # the refinement adds a delta


def test_export_onnx_refuses_missing_weights(tmp_path):
    p = subprocess.run([str(TRAIN), "export-onnx", "--weights", str(tmp_path / "nope"), "--out",
                        str(tmp_path / "x.onnx")], capture_output=True, text=True, timeout=60)
    assert p.returncode != 0
    assert "nope" in p.stderr


def test_bench_model_reports_every_row():
    """`treeon bench model` (the benchmark behind docs/benchmarks.md) on the tiny network:
    one row per backend × network × batch, with counted FLOPs, a matmul fraction and memory."""
    from conftest import BIN
    p = subprocess.run([str(BIN), "bench", "model", "--presets", "tiny", "--batches", "1,2",
                        "--runs", "1", "--radius-m", "2"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert re.search(r"1024² f32 matmul [\d.]+ GFLOP/s", p.stdout)
    rows = [l.split("|")[1:-1] for l in p.stdout.splitlines() if l.startswith("| tiny ")]
    assert [int(r[2]) for r in rows] == [1, 2]
    for r in rows:
        ms, net_ms, post_ms = float(r[3]), float(r[4]), float(r[5])
        assert ms > 0 and abs(ms - net_ms - post_ms) < 0.05 * ms + 0.2
        assert float(r[7]) > 0 and r[9].strip().endswith("%")
        assert int(r[10]) > 0 and float(r[11]) > 0  # points per tree, peak RSS MiB
    bad = subprocess.run([str(BIN), "bench", "model", "--presets", "huge"], capture_output=True, text=True)
    assert bad.returncode != 0 and "unknown preset" in bad.stderr
