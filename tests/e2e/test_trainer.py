"""The offline generator through its command line: files read back with laspy and GDAL."""

import csv
import re
import hashlib
import json
import os
import struct
import shutil
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parents[2]
TRAIN = Path(os.environ.get("TREEON_TRAIN_BIN", ROOT / "target" / "debug" / "treeon-train"))
SMALL = ["--suns", "2", "--points", "1500", "--dsm-points", "1200"]


def run(*args, ok=True):
    p = subprocess.run([str(TRAIN), *map(str, args)], capture_output=True, text=True, timeout=600)
    if ok:
        assert p.returncode == 0, p.stderr
    return p


def png_size(path):
    head = Path(path).read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return struct.unpack(">II", head[16:24])


def gdalinfo(path):
    return json.loads(subprocess.run(["gdalinfo", "-json", str(path)], capture_output=True, text=True, check=True).stdout)


def digest(folder):
    h = hashlib.sha256()
    for f in sorted(p for p in Path(folder).rglob("*") if p.is_file()):
        h.update(f.relative_to(folder).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "ds"
    p = run("synth", "--trees", 4, "--seed", 7, *SMALL, "--out", out)
    assert "4 samples made" in p.stdout
    return out


def test_sample_files_are_standard_and_consistent(dataset):
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["trees"] == 4 and manifest["spec"]["suns"] == 2
    assert len(json.loads((dataset / "species.json").read_text())) == 18
    for i in range(4):
        d = dataset / "samples" / f"{i:05d}"
        rec = json.loads((d / "tree.json").read_text())
        gt = laspy.read(d / "gt.las")
        assert len(gt.points) == rec["gt_points"] and 1400 <= len(gt.points) <= 1500
        assert gt.header.point_format.id == 7 and np.asarray(gt.green).max() > 0
        z = np.asarray(gt.z)
        assert abs(z.max() - rec["height_m"]) < 1e-2 and z.min() > -0.5
        assert set(np.unique(gt.user_data)) <= {0, 1} and (np.asarray(gt.user_data) == 1).any()
        dsm_pts = laspy.read(d / "dsm_points.las")
        assert len(dsm_pts.points) == 1200
        assert np.asarray(dsm_pts.z).max() <= rec["dsm_png_max_m"] + 1e-3
        info = gdalinfo(d / "dsm.tif")
        assert info["size"] == [rec["dsm_px"], rec["dsm_px"]]
        assert info["bands"][0]["type"] == "Float32"
        assert info["geoTransform"][1] == rec["dsm_res_m"]
        assert png_size(d / "dsm.png") == (rec["dsm_px"], rec["dsm_px"])
        assert len(rec["suns"]) == 2
        for sun in rec["suns"]:
            assert png_size(d / sun["ortho"]) == (rec["ortho_px"], rec["ortho_px"])
            assert png_size(d / sun["shadow"]) == (rec["ortho_px"], rec["ortho_px"])
            assert abs(np.linalg.norm(sun["vector"]) - 1) < 1e-9
            assert 40 <= sun["elevation_deg"] <= 70 and 0.5 <= sun["angular_diameter_deg"] <= 10
        for s in rec["silhouettes"]:
            assert png_size(d / s) == (90, 90)
        assert rec["species"] in {s["name"] for s in json.loads((dataset / "species.json").read_text())}


def test_rerun_skips_and_same_seed_same_bytes(dataset, tmp_path):
    p = run("synth", "--trees", 4, "--seed", 7, *SMALL, "--out", dataset)
    assert "0 samples made, 4 already there" in p.stdout
    other = tmp_path / "again"
    run("synth", "--trees", 4, "--seed", 7, *SMALL, "--out", other)
    assert digest(dataset / "samples") == digest(other / "samples")
    third = tmp_path / "seed8"
    run("synth", "--trees", 1, "--seed", 8, *SMALL, "--out", third)
    assert (third / "samples/00000/gt.las").read_bytes() != (dataset / "samples/00000/gt.las").read_bytes()


def test_interrupted_sample_is_redone(dataset, tmp_path):
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(dataset), str(copy)], check=True)
    (copy / "samples/00002/tree.json").unlink()  # as if killed before the rename
    p = run("synth", "--trees", 4, "--seed", 7, *SMALL, "--out", copy)
    assert "1 samples made, 3 already there" in p.stdout
    assert digest(copy / "samples") == digest(dataset / "samples")


@pytest.mark.parametrize(
    "override,needle",
    [
        ({"--trees": "0"}, "trees = 0"),
        ({"--suns": "0"}, "suns must be"),
        ({"--ortho-res-m": "0"}, "ortho_res_m must be"),
        ({"--footprint": "fixed", "--footprint-side-m": "1"}, "fixed footprint must be"),
        ({"--points": "5"}, "points and dsm_points must be"),
    ],
)
def test_bad_arguments_are_clear_errors(tmp_path, override, needle):
    opts = {"--trees": "2", "--suns": "2", "--points": "1500", "--dsm-points": "1200", **override}
    out = tmp_path / "bad"
    p = run("synth", *[v for kv in opts.items() for v in kv], "--out", out, ok=False)
    assert p.returncode != 0 and needle in p.stderr, p.stderr
    assert not (out / "samples").exists()


def test_unwritable_or_foreign_folder(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    p = run("synth", "--trees", 1, *SMALL, "--out", blocker / "sub", ok=False)
    assert p.returncode != 0 and str(blocker) in p.stderr
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    p = run("synth", "--trees", 1, *SMALL, "--out", foreign, ok=False)
    assert p.returncode != 0 and "not a treeon dataset" in p.stderr
    assert sorted(x.name for x in foreign.iterdir()) == ["notes.txt"]


def test_region_with_ground_truth_clouds(tmp_path):
    out = tmp_path / "region"
    run("region", "--size-m", 150, "--trees", 10, "--seed", 5, "--out", out)
    trees = json.loads((out / "trees.json").read_text())
    assert len(trees) >= 8
    info = gdalinfo(out / "ortho.tif")
    assert info["size"] == [500, 500] and len(info["bands"]) == 3
    assert "31287" in json.dumps(info["coordinateSystem"])
    west, north = info["geoTransform"][0], info["geoTransform"][3]
    for t in trees:
        cloud = laspy.read(out / t["cloud"])
        assert len(cloud.points) == 6000
        x, y, z = np.asarray(cloud.x), np.asarray(cloud.y), np.asarray(cloud.z)
        assert west <= x.min() and x.max() <= west + 150 and north - 150 <= y.min() and y.max() <= north
        assert abs(z.max() - t["apex"][2]) < 1e-2
        assert abs(np.hypot(x - t["x"], y - t["y"]).max() - t["crown_radius_m"]) < 1.0
    dsm = gdalinfo(out / "dsm.tif")
    assert dsm["size"] == [150, 150] and dsm["bands"][0]["type"] == "Float32"


def test_contact_sheet(tmp_path):
    out = tmp_path / "sheet.png"
    run("contact-sheet", "--suns", 1, "--points", 1500, "--dsm-points", 500, "--out", out)
    assert png_size(out) == (480, 160 * 18)  # one row per species


def tiny_fit_args(data, out, *extra):
    return ["--data", data, "--out", out, "--preset", "tiny", "--epochs", "1", "--batch", "4",
            "--queries", "256", "--splat-points", "64", "--image-size", "32", "--test-trees", "3",
            "--val-limit", "4", *extra]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("fitdata") / "d"
    run("synth", "--trees", 16, "--suns", 2, "--points", 800, "--dsm-points", 300, "--out", out)
    return out


def test_fit_writes_log_checkpoint_and_loadable_weights(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    p = run("fit", *tiny_fit_args(tiny_dataset, out))
    assert "finished 1 epochs" in p.stdout
    rows = (out / "log.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,lr,seconds,samples_per_s,train_total")
    assert len(rows) == 2
    vals = dict(zip(rows[0].split(","), rows[1].split(",")))
    assert float(vals["val_total"]) > 0 and float(vals["samples_per_s"]) > 0
    # The epoch's total is the sum of its weighted parts.
    parts = sum(float(vals[f"train_{k}"]) for k in ["occupancy", "colour", "shadow", "silhouette"])
    assert abs(parts - float(vals["train_total"])) < 1e-4
    assert (out / "log.png").stat().st_size > 1000
    # A second start without --resume is refused, naming the way out.
    again = run("fit", *tiny_fit_args(tiny_dataset, out), ok=False)
    assert again.returncode != 0 and "--resume" in again.stderr
    # The share of queries near the truth is an option of the run: checked, and part of
    # what a resumed run must match.
    bad = run("fit", *tiny_fit_args(tiny_dataset, tmp_path / "bad"), "--near-surface-share", "1.5", ok=False)
    assert bad.returncode != 0 and "--near-surface-share is a share between 0 and 1" in bad.stderr
    other = run("fit", *tiny_fit_args(tiny_dataset, out), "--resume", "--near-surface-share", "0.5", ok=False)
    assert other.returncode != 0 and "made with other options" in other.stderr, other.stderr
    # The best weights evaluate; a baseline on the same test trees too.
    p = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
            "--csv", tmp_path / "trees.csv")
    assert "| network" in p.stdout
    trees = (tmp_path / "trees.csv").read_text().splitlines()
    assert trees[0].startswith("index,species,height_m,points,cd_m2") and len(trees) == 4
    # F1's two parts, per tree and as means; F1 is their harmonic mean.
    for row in csv.DictReader(trees):
        pr, rc, f1 = (float(row[k]) for k in ["precision_unit", "recall_unit", "f1_unit"])
        assert 0 <= pr <= 1 and 0 <= rc <= 1
        assert abs(f1 - (2 * pr * rc / (pr + rc) if pr + rc > 0 else 0)) < 2e-4, row
    assert re.search(r"F1 @ ε unit from precision [0-9.]+, recall [0-9.]+", p.stdout), p.stdout
    # The test tree COV takes each cloud for: one of the test trees, and COV is the share
    # of the test trees so taken.
    rows = list(csv.DictReader(trees))
    indices = {r["index"] for r in rows}
    assert all(r["nearest_index"] in indices and float(r["nearest_cd_m2"]) >= 0 for r in rows), rows
    cov = re.search(r"\| network [^|]+ \| 3 \| (?:[^|]+ \| ){4}([0-9.]+) % \|", p.stdout)
    assert cov, p.stdout
    taken = len({r["nearest_index"] for r in rows})
    assert abs(float(cov.group(1)) - 100 * taken / 3) < 0.06, (cov.group(1), rows)
    t = subprocess.run([sys.executable, str(ROOT / "trainer" / "scripts" / "clouds.py"), "taken",
                        str(tmp_path / "trees.csv")], capture_output=True, text=True, check=True, timeout=60)
    assert f"COV {cov.group(1)} %" in t.stdout, t.stdout
    # With the dataset: the trees taken against the clouds' own, and COV counted both ways.
    t = subprocess.run([sys.executable, str(ROOT / "trainer" / "scripts" / "clouds.py"), "taken",
                        str(tmp_path / "trees.csv"), str(tiny_dataset)],
                       capture_output=True, text=True, check=True, timeout=60)
    own = sum(r["nearest_index"] == r["index"] for r in rows)
    split = re.search(r"COV = (\d+) own \+ (\d+) = (\d+)", t.stdout)
    if own < 3:
        assert split and int(split.group(1)) == own and int(split.group(3)) == taken, t.stdout
        assert "crown base higher by" in t.stdout, t.stdout
    else:
        assert not split, t.stdout
    # The crowns' shape in each sample's height model, per species: ten levels in [0, 1].
    m = re.search(r"\| [A-Za-z ]+ \| \d+ \| ((?:[0-9.]+ ){9}[0-9.]+) \|", p.stdout)
    assert m and all(0 <= float(v) <= 1 for v in m.group(1).split()), p.stdout
    # The paper's plain top-K and another spread are valid; a malformed spread is refused.
    for spread in ["0", "32,0.4"]:
        p = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
                "--spread", spread)
        assert "| network" in p.stdout
    bad = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
              "--spread", "48", ok=False)
    assert bad.returncode != 0 and "CELLS,MIN_P" in bad.stderr, bad.stderr
    # Other queries per tree (a grid and two refinements) and another top-K: a valid
    # evaluation; a malformed top-K is refused.
    p = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
            "--queries", "512,256,256", "--top-k", "5000,100,400")
    assert "| network" in p.stdout
    for top_k in ["5000,100", "5000,400,100"]:
        bad = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
                  "--top-k", top_k, ok=False)
        assert bad.returncode != 0 and "PER_VOLUME,MIN,MAX" in bad.stderr, bad.stderr
    # Queries under the measured surface: another count and depth, or none, are valid
    # evaluations; a count that is not whole, or a negative depth, is refused.
    rows = []
    for surface in ["0", "64,1.5"]:
        p = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
                "--surface-queries", surface)
        rows.append(next(line for line in p.stdout.splitlines() if line.startswith("| network")))
    assert rows[0] != rows[1], "the queries under the surface change the clouds"
    for surface in ["64.5,0.5", "64,-1", "64"]:
        bad = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
                  "--surface-queries", surface, ok=False)
        assert bad.returncode != 0 and "--surface-queries takes N,DEPTH_M" in bad.stderr, \
            bad.stderr
    # The network is asked only in cells the height envelope can admit a point of: fewer
    # queries answered than with every cell asked.
    answered = {}
    for flag in ["true", "false"]:
        p = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
                "--envelope-queries", flag)
        m = re.search(r"the network answered (\d+) queries per tree", p.stdout)
        assert m, p.stdout
        answered[flag] = int(m.group(1))
    assert 0 < answered["true"] < answered["false"], answered
    p = run("eval", "--data", tiny_dataset, "--baseline", "ellipsoid", "--test-trees", 3)
    assert "| ellipsoid + trunk | 3 |" in p.stdout
    assert "queries per tree" not in p.stdout
    assert "at ≤ 2048 points per cloud" in p.stdout
    # Every point in COV, the DSM envelope filter and the COV diagnosis.
    p = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
            "--cov-points", 0, "--dsm-envelope", 0.02, "--diagnose")
    assert "at every point" in p.stdout
    m = re.search(r"COV diagnosis: ([0-9.]+) % .*own CD ([0-9.]+) m², nearest other tree "
                  r"([0-9.]+) m², sampling noise .* ([0-9.]+) m²", p.stdout)
    assert m, p.stdout
    share, own, other, noise = map(float, m.groups())
    assert 0 <= share <= 100 and own > 0 and other > 0 and noise > 0


def test_a_locally_conditioned_network_trains_stays_under_the_surface_and_exports(tiny_dataset, tmp_path):
    out = tmp_path / "local"
    args = tiny_fit_args(tiny_dataset, out)
    args[args.index("tiny")] = "tiny-local"
    p = run("fit", *args, "--augment", "--keep-epochs")
    assert "finished 1 epochs" in p.stdout
    # --keep-epochs: each epoch's weights beside the best (here the one epoch is the best).
    kept = out / "epochs" / "001"
    assert (kept / "config.json").read_bytes() == (out / "best" / "config.json").read_bytes()
    a, b = load_file(kept / "model.safetensors"), load_file(out / "best" / "model.safetensors")
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)
    config = json.loads((out / "best" / "config.json").read_text())
    assert config["height_features"] and config["pixel_features"]
    # The served pipeline keeps every point under the measured surface (the envelope): no
    # point more than 0.5 m above it; without the envelope an untrained network's do float.
    p = run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
            "--csv", tmp_path / "local.csv")
    assert "| network" in p.stdout and "top-view IoU" in p.stdout and "| species |" in p.stdout
    rows = list(csv.DictReader((tmp_path / "local.csv").open()))
    assert len(rows) == 3 and all(float(r["above_share"]) == 0.0 for r in rows), rows
    assert all(0.0 < float(r["top_iou"]) <= 1.0 for r in rows), rows
    run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
        "--envelope", "false", "--csv", tmp_path / "loose.csv")
    loose = list(csv.DictReader((tmp_path / "loose.csv").open()))
    assert max(float(r["above_share"]) for r in loose) > 0.0, loose
    # The colours follow the orthophoto's crown (matched), closer than the network's own.
    run("eval", "--data", tiny_dataset, "--weights", out / "best", "--test-trees", 3,
        "--colour-match", "false", "--csv", tmp_path / "own.csv")
    own = list(csv.DictReader((tmp_path / "own.csv").open()))
    matched = sum(float(r["delta_e_top"]) for r in rows)
    assert matched < sum(float(r["delta_e_top"]) for r in own), (rows, own)
    # ONNX: the local inputs are graph inputs, and onnxruntime runs the graph.
    onnx_file = tmp_path / "local.onnx"
    run("export-onnx", "--weights", out / "best", "--out", onnx_file)
    import onnxruntime as ort
    s = ort.InferenceSession(str(onnx_file))
    names = [i.name for i in s.get_inputs()]
    assert names == ["image", "dsm", "queries", "heights", "taps", "tap_weights"], names
    b, n = 2, 50
    logits, = s.run(["logits"], local_onnx_feeds(config, b, n, 1))
    assert logits.shape == (b, n) and np.isfinite(logits).all()


def local_onnx_feeds(config, b, n, seed):
    """Random inputs for a locally conditioned graph of `config` (plain height features): b
    trees of n queries, the taps' weights summing to 1."""
    px, side = config["image_px"], config["image_px"] // 4
    rng = np.random.default_rng(seed)
    w = rng.random((b, n, 4), dtype=np.float32)
    return {
        "image": rng.random((b, 3, px, px), dtype=np.float32),
        "dsm": rng.random((b, config["dsm_points"], 3), dtype=np.float32),
        "queries": rng.random((b, n, 3), dtype=np.float32),
        "heights": rng.random((b, n, 4), dtype=np.float32),
        "taps": rng.integers(0, side * side, (b, n * 4)).astype(np.int64),
        "tap_weights": w / w.sum(2, keepdims=True),
    }


def test_a_network_grows_the_height_context_from_local_weights(tiny_dataset, tmp_path):
    """fit --init grows a plain height-feature network into `*-context` (docs/model.md): the
    new inputs start at zero weight; the grown run evaluates and exports with 11 height
    features per query; weights of another shape (here without height features) are
    refused (the refusals of the growth itself: model/src/network/init.rs's unit test)."""
    local, grown = tmp_path / "local", tmp_path / "grown"
    args = tiny_fit_args(tiny_dataset, local)
    args[args.index("tiny")] = "tiny-local"
    run("fit", *args)
    args = tiny_fit_args(tiny_dataset, grown, "--init", local / "best")
    args[args.index("tiny")] = "tiny-context"
    p = run("fit", *args)
    assert "finished 1 epochs" in p.stdout
    config = json.loads((grown / "best" / "config.json").read_text())
    assert config["height_context"] and config["height_features"], config
    p = run("eval", "--data", tiny_dataset, "--weights", grown / "best", "--test-trees", 3)
    assert "| network" in p.stdout
    onnx_file = tmp_path / "grown.onnx"
    run("export-onnx", "--weights", grown / "best", "--out", onnx_file)
    import onnxruntime as ort
    s = ort.InferenceSession(str(onnx_file))
    heights = next(i for i in s.get_inputs() if i.name == "heights")
    assert heights.shape[2] == 11, heights.shape
    # A network without height features has nothing to grow from.
    plain = tmp_path / "plain"
    run("fit", *tiny_fit_args(tiny_dataset, plain))
    args = tiny_fit_args(tiny_dataset, tmp_path / "refused", "--init", plain / "best")
    args[args.index("tiny")] = "tiny-context"
    p = run("fit", *args, ok=False)
    assert p.returncode != 0 and "not the --preset's configuration" in p.stderr, p.stderr


def test_a_colour_layer_grows_and_trains_alone_with_bark_weighted(tiny_dataset, tmp_path):
    """fit --init grows `*-colour`'s hidden colour layer from plain weights, and
    --colour-only --bark-colour-weight trains that layer alone (docs/model.md): every other
    weight stays bit for bit; eval reports the bark's and the foliage's ΔE00 per tree; the
    grown network exports and runs in onnxruntime; a weight of 0, or --colour-only without
    --init, is refused."""
    local, grown = tmp_path / "local", tmp_path / "grown"
    args = tiny_fit_args(tiny_dataset, local)
    args[args.index("tiny")] = "tiny-local"
    run("fit", *args)
    args = tiny_fit_args(tiny_dataset, grown, "--init", local / "best", "--colour-only",
                         "--bark-colour-weight", "4", "--lr", "0.01")
    args[args.index("tiny")] = "tiny-colour"
    p = run("fit", *args)
    assert "finished 1 epochs" in p.stdout
    assert json.loads((grown / "best" / "config.json").read_text())["colour_hidden"] == 8
    before = load_file(local / "best" / "model.safetensors")
    after = load_file(grown / "best" / "model.safetensors")
    # The colour layer is new; everything else, the colour head's linear map too, is the
    # plain run's bit for bit; the layer's output grew at zero and was trained.
    layer = {k for k in after if k.startswith("colour_mlp.")}
    assert layer and sorted(set(after) - layer) == sorted(before), sorted(after)
    for k in before:
        assert np.array_equal(before[k], after[k]), f"{k} moved"
    assert np.abs(after["colour_mlp.out.weight"]).max() > 0
    p = run("eval", "--data", tiny_dataset, "--weights", grown / "best", "--test-trees", 3,
            "--csv", tmp_path / "grown.csv")
    assert "ΔE00 of the ground truth's points" in p.stdout and "bark" in p.stdout
    rows = list(csv.DictReader((tmp_path / "grown.csv").open()))
    assert all(float(r["delta_e00_foliage"]) >= 0 for r in rows), rows
    assert any(float(r["delta_e00_bark"]) > 0 for r in rows), rows
    onnx_file = tmp_path / "grown.onnx"
    run("export-onnx", "--weights", grown / "best", "--out", onnx_file)
    import onnxruntime as ort
    s = ort.InferenceSession(str(onnx_file))
    config = json.loads((grown / "best" / "config.json").read_text())
    b, n = 2, 50
    colours, = s.run(["colours"], local_onnx_feeds(config, b, n, 2))
    assert colours.shape == (b, n, 3) and ((colours >= 0) & (colours <= 1)).all()
    # The flags' misuse is refused before any work.
    for bad in (["--bark-colour-weight", "0"], ["--colour-only"]):
        args = tiny_fit_args(tiny_dataset, tmp_path / "bad", *bad)
        p = run("fit", *args, ok=False)
        assert p.returncode != 0 and ("--bark-colour-weight" in p.stderr or "--init" in p.stderr), p.stderr


def test_twins_share_their_trees_size_not_their_branches(tiny_dataset, tmp_path):
    """treeon-train twins (docs/evaluation.md, "A tree's twin"): per test tree a cloud of the
    same species and size grown from other branches, which eval --clouds scores; another
    generator version's dataset is refused."""
    out = tmp_path / "twins"
    p = run("twins", "--data", tiny_dataset, "--out", out, "--test-trees", 3, "--twin", 1)
    files = sorted(out.glob("*.las"))
    assert [f.name for f in files] == ["00013.las", "00014.las", "00015.las"], files
    for f in files:
        twin = laspy.read(f)
        gt = laspy.read(tiny_dataset / "samples" / f.stem / "gt.las")
        assert len(twin.points) == len(gt.points)
        top, gt_top = float(np.max(twin.z)), float(np.max(gt.z))
        assert abs(top - gt_top) < 0.1 * gt_top, (top, gt_top)
        # Other branches: the clouds are not the same points.
        assert not np.allclose(np.sort(np.asarray(twin.x)), np.sort(np.asarray(gt.x)))
    again = tmp_path / "again"
    run("twins", "--data", tiny_dataset, "--out", again, "--test-trees", 3, "--twin", 1)
    assert all(f.read_bytes() == (again / f.name).read_bytes() for f in files)
    p = run("eval", "--data", tiny_dataset, "--clouds", out, "--test-trees", 3)
    assert "| clouds" in p.stdout
    old = tmp_path / "old"
    old.mkdir()
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    manifest["generator_version"] -= 1
    (old / "manifest.json").write_text(json.dumps(manifest))
    p = run("twins", "--data", old, "--out", tmp_path / "x", ok=False)
    assert p.returncode != 0 and "generator version" in p.stderr, p.stderr


def test_ablations_train_and_evaluate_twelve_runs(tiny_dataset, tmp_path):
    out = tmp_path / "abl"
    run("ablations", *tiny_fit_args(tiny_dataset, out))
    table = (out / "ablations.md").read_text()
    rows = [l for l in table.splitlines() if l.startswith("| ") and not l.startswith("| inputs")]
    assert len(rows) == 12, table
    for inputs in ["Dsm", "Ortho", "Both"]:
        for losses in ["bce", "bce+shadow", "bce+silhouette", "all"]:
            assert f"| {inputs} | {losses} |" in table
    # The runs leave their checkpoints; a rerun resumes them instead of refusing.
    assert (out / "both-all" / "checkpoint" / "state.json").exists()
    run("ablations", *tiny_fit_args(tiny_dataset, out))


def summary(stdout):
    """The summary row's metrics: CD, NCD, F1 unit, F1 m, COV, ΔE00."""
    row = next(l for l in stdout.splitlines() if l.startswith("| ") and "| 3 |" in l)
    cells = [c.strip() for c in row.strip("|").split("|")][2:]
    return [float(c.rstrip(" %")) for c in cells]


def xyz_of(las):
    return np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], 1)


def test_saved_clouds_read_back_and_evaluate_to_the_same_metrics(tiny_dataset, tmp_path):
    # The network with the observed surface: every evaluated cloud written as LAS.
    weights = tmp_path / "w"
    run("init-model", "--preset", "tiny", "--seed", 2, "--out", weights)
    clouds = tmp_path / "clouds"
    plain = run("eval", "--data", tiny_dataset, "--weights", weights, "--test-trees", 3,
                "--fuse-surface", 0, "--csv", tmp_path / "plain.csv")
    p = run("eval", "--data", tiny_dataset, "--weights", weights, "--test-trees", 3,
            "--fuse-surface", 1.0, "--surface-gap", "inf", "--save-clouds", clouds,
            "--csv", tmp_path / "fused.csv")
    files = sorted(clouds.glob("*.las"))
    assert [f.name for f in files] == ["00013.las", "00014.las", "00015.las"]
    points = {int(l.split(",")[0]): int(l.split(",")[3])
              for l in (tmp_path / "fused.csv").read_text().splitlines()[1:]}
    plain_points = {int(l.split(",")[0]): int(l.split(",")[3])
                    for l in (tmp_path / "plain.csv").read_text().splitlines()[1:]}
    for f in files:
        las = laspy.read(f)
        i = int(f.stem)
        # Every point of the evaluated cloud, with colours; with the whole surface at one
        # point per network point, twice the network's own.
        assert len(las.points) == points[i] == 2 * plain_points[i]
        assert las.header.point_format.id == 7 and np.asarray(las.red).max() > 0
        gt = laspy.read(tiny_dataset / "samples" / f"{i:05d}" / "gt.las")
        # The same frame as the ground truth (the tree's metres, trunk foot at the origin).
        gx = np.asarray(gt.x)
        assert gx.min() - 1 <= float(np.median(las.x)) <= gx.max() + 1
    # The saved clouds evaluated as "clouds made elsewhere" give the network's metrics back
    # (LAS keeps millimetres; colours are 8-bit either way).
    again = run("eval", "--data", tiny_dataset, "--clouds", clouds, "--test-trees", 3)
    assert "| clouds " in again.stdout
    a, b = summary(p.stdout), summary(again.stdout)
    assert all(abs(x - y) <= 0.002 * max(1.0, abs(x)) for x, y in zip(a, b)), (a, b)
    assert summary(plain.stdout) != a
    # The analysis script reads them too: statistics against gt.las, and a thinned copy
    # that evaluates (fewer points, every one of them from the saved cloud).
    script = ROOT / "trainer" / "scripts" / "clouds.py"
    st = subprocess.run([sys.executable, str(script), "stats", str(tiny_dataset), str(clouds)],
                        capture_output=True, text=True, timeout=120)
    assert st.returncode == 0 and "3 clouds" in st.stdout and "radius p50" in st.stdout, st.stderr
    thin = tmp_path / "thin"
    subprocess.run([sys.executable, str(script), "thin", str(clouds), str(thin), "0.5"], check=True, timeout=120)
    for f in files:
        a_, t_ = xyz_of(laspy.read(f)), xyz_of(laspy.read(thin / f.name))
        assert 0 < len(t_) < len(a_)
        assert {tuple(p) for p in t_.round(3)} <= {tuple(p) for p in a_.round(3)}
    run("eval", "--data", tiny_dataset, "--clouds", thin, "--test-trees", 3)
    # A gap of 0 m keeps no surface point: the network's own cloud.
    none = run("eval", "--data", tiny_dataset, "--weights", weights, "--test-trees", 3,
               "--fuse-surface", 1.0, "--surface-gap", 0)
    assert summary(none.stdout) == summary(plain.stdout)
    # A missing cloud is an error naming the file.
    files[0].unlink()
    bad = run("eval", "--data", tiny_dataset, "--clouds", clouds, "--test-trees", 3, ok=False)
    assert bad.returncode != 0 and "00013.las" in bad.stderr, bad.stderr


def test_the_label_threshold_bounds_what_a_perfect_network_scores(tiny_dataset, tmp_path):
    # A perfect occupancy network labels occupied what lies closer than τ to the ground
    # truth; F1 counts a point as right within ε = 0.02. At τ > ε the shell between them
    # is wrong by construction (docs/evaluation.md, "The label threshold").
    script = ROOT / "trainer" / "scripts" / "clouds.py"
    f1 = {}
    for tau in ("0.026", "0.016"):
        out = tmp_path / tau
        subprocess.run([sys.executable, str(script), "oracle", str(tiny_dataset), str(out), tau, "3"],
                       check=True, timeout=300)
        files = sorted(out.glob("*.las"))
        assert [f.name for f in files] == ["00013.las", "00014.las", "00015.las"]
        for f in files:
            las = laspy.read(f)
            assert 0 < len(las.points) <= 12_000 and np.asarray(las.red).max() > 0
        f1[tau] = summary(run("eval", "--data", tiny_dataset, "--clouds", out, "--test-trees", 3).stdout)[2]
    assert f1["0.016"] >= 0.95, f1
    assert f1["0.026"] < f1["0.016"] - 0.05, f1
    # Where the clouds miss: at τ 0.016 no point is further than ε from the truth; at 0.026
    # some are, all of them within 2ε.
    for tau, wrong in [("0.016", lambda w: w == 0.0), ("0.026", lambda w: w > 0.0)]:
        e = subprocess.run([sys.executable, str(script), "errors", str(tiny_dataset), str(tmp_path / tau)],
                           capture_output=True, text=True, timeout=300)
        assert e.returncode == 0 and "3 clouds, eps 0.02" in e.stdout, e.stderr
        m = re.search(r"points wrong ([0-9.]+):.*by more than 2 eps ([0-9.]+)", e.stdout)
        assert m and wrong(float(m.group(1))) and float(m.group(2)) == 0.0, e.stdout


def test_the_offsets_analysis_moves_clouds_back_towards_their_trees(tmp_path):
    """clouds.py offsets (docs/evaluation.md, "Where the mass lies at crown scale"): on
    lattices of truth points, clouds moved east and up come back by their own trees'
    smoothed offsets and by their species' mean field (trees of other sizes, scaled), a tree
    with no other of its species is not moved by the species' field, and each part option
    moves only its part (skin: what a height model sees)."""
    script = ROOT / "trainer" / "scripts" / "clouds.py"
    data, moved = tmp_path / "data", tmp_path / "moved"
    moved.mkdir()
    g = np.arange(-4.0, 4.01, 2.0)
    lattice = np.stack(np.meshgrid(g, g, g + 5.0), -1).reshape(-1, 3)
    rng = np.random.default_rng(3)
    move = np.array([0.4, 0.0, 0.3])
    sizes = {"00000": ("Lattice", 1.0), "00001": ("Lattice", 1.5), "00002": ("Lattice", 2.0),
             "00003": ("Alone", 1.0)}

    def write(path, pts):
        las = laspy.LasData(laspy.LasHeader(point_format=2, version="1.2"))
        las.header.scales, las.header.offsets = [0.001] * 3, [0.0] * 3
        las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
        las.write(path)

    noise = {}
    for name, (species, k) in sizes.items():
        sample = data / "samples" / name
        sample.mkdir(parents=True)
        (sample / "tree.json").write_text(json.dumps({"species": species}))
        write(sample / "gt.las", k * lattice)
        noise[name] = rng.normal(0, 0.03, (20 * len(lattice), 3))
        cloud = np.repeat(k * lattice, 20, 0) + noise[name]
        write(moved / f"{name}.las", cloud + k * move)

    def offsets(how, part="all"):
        out = tmp_path / f"{how}-{part}"
        r = subprocess.run([sys.executable, str(script), "offsets", str(data), str(moved), str(out), "3.0", how,
                            part], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and re.search(r"4 clouds moved, median shift [0-9.]+ m", r.stdout), r
        if how == "species":
            assert "1 with no other cloud of their species" in r.stdout, r.stdout
        return lambda name: xyz_of(laspy.read(out / f"{name}.las"))

    own, species = offsets("own"), offsets("species")
    parts = {p: offsets("own", p) for p in ("z", "xy", "upper", "lower", "skin", "inner")}
    for name, (kind, k) in sizes.items():
        before = xyz_of(laspy.read(moved / f"{name}.las"))
        shift = lambda after: (after - before).mean(0)
        assert np.abs(shift(own(name)) + k * move).max() < 0.05, (name, shift(own(name)))
        want = np.zeros(3) if kind == "Alone" else -k * move
        assert np.abs(shift(species(name)) - want).max() < 0.05, (name, shift(species(name)))
        assert np.abs(shift(parts["z"](name)) - [0, 0, -k * move[2]]).max() < 0.05, name
        assert np.abs(shift(parts["xy"](name)) - [-k * move[0], 0, 0]).max() < 0.05, name
        low = before[:, 2] < 0.5 * (k * lattice[:, 2].max())
        # skin: within 1 m under the truth's top in its 1 m column (the lattice's top layer,
        # 0.3 k above it); the layers under it lie 1.7 k m deeper. Only points whose column
        # is their lattice point's (north of it: the move is east) are checked there.
        top = np.repeat(k * lattice[:, 2], 20) == k * lattice[:, 2].max()
        clear = noise[name][:, 1] > 1e-3
        every = np.ones(len(before), bool)
        for part, still, checked in (("upper", low, every), ("lower", ~low, every),
                                     ("skin", clear & ~top, clear), ("inner", top, clear)):
            after = parts[part](name)
            assert np.allclose(after[still], before[still], atol=2e-3), (part, name)
            gone = checked & ~still
            assert np.abs(after[gone] - before[gone] + k * move).mean() < 0.05, (part, name)


def test_the_analysis_scripts_swap_cut_and_lift_shadows(tiny_dataset, tmp_path):
    """clouds.py swap and slices, and no_shadow.py (docs/evaluation.md, "What keeps COV and
    F1 under their bars"), on clouds any method made: here the label oracle's."""
    from PIL import Image

    script = ROOT / "trainer" / "scripts" / "clouds.py"
    pred = tmp_path / "pred"
    subprocess.run([sys.executable, str(script), "oracle", str(tiny_dataset), str(pred), "0.03", "3"],
                   check=True, timeout=300)
    mm = lambda pts: {tuple(p) for p in np.round(pts, 3)}
    for part in ("upper", "lower"):
        out = tmp_path / part
        subprocess.run([sys.executable, str(script), "swap", str(tiny_dataset), str(pred), str(out), "0.5", part],
                       check=True, timeout=120)
        for f in sorted(pred.glob("*.las")):
            own, mixed = xyz_of(laspy.read(f)), xyz_of(laspy.read(out / f.name))
            gt = xyz_of(laspy.read(tiny_dataset / "samples" / f.stem / "gt.las"))
            cut = 0.5 * gt[:, 2].max()
            above = lambda c: c[c[:, 2] >= cut] if part == "upper" else c[c[:, 2] < cut]
            below = lambda c: c[c[:, 2] < cut] if part == "upper" else c[c[:, 2] >= cut]
            # The swapped part is the truth's own, the rest the cloud's.
            assert mm(above(mixed)) == mm(above(gt)) and mm(below(mixed)) == mm(below(own)), f
        run("eval", "--data", tiny_dataset, "--clouds", out, "--test-trees", 3)
    # Another tree's lower half (the same species where the test trees have one): it runs and
    # keeps the cloud's own upper half.
    other = tmp_path / "other"
    sw = subprocess.run([sys.executable, str(script), "swap", str(tiny_dataset), str(pred), str(other), "0.5",
                         "lower-other"], capture_output=True, text=True, timeout=120)
    assert sw.returncode == 0 and re.search(r"\d+ of 3 trees took another tree's lower part", sw.stdout), sw
    for f in sorted(pred.glob("*.las")):
        gt_top = float(np.max(laspy.read(tiny_dataset / "samples" / f.stem / "gt.las").z))
        own, mixed = xyz_of(laspy.read(f)), xyz_of(laspy.read(other / f.name))
        assert mm(mixed[mixed[:, 2] >= 0.5 * gt_top]) == mm(own[own[:, 2] >= 0.5 * gt_top]), f
    run("eval", "--data", tiny_dataset, "--clouds", other, "--test-trees", 3)
    # Vertical cuts: a row per tree, orthophoto | truth | each folder's cloud.
    sheet = tmp_path / "slices.png"
    subprocess.run([sys.executable, str(script), "slices", str(tiny_dataset), str(sheet), "0.4", str(pred)],
                   check=True, timeout=120)
    assert Image.open(sheet).size == (3 * 200 + 4 * 6, 3 * 206 + 6)
    # Trunks: truth | each folder's cloud, the lowest half of the height; the `lower` swap
    # holds the truth's own points there, so its panel is the truth's, pixel for pixel.
    trunks = tmp_path / "trunks.png"
    subprocess.run([sys.executable, str(script), "trunks", str(tiny_dataset), str(trunks), str(pred),
                    str(tmp_path / "lower")], check=True, timeout=120)
    page = np.asarray(Image.open(trunks).convert("RGB"))
    assert page.shape == (3 * 206 + 6, 3 * 200 + 4 * 6, 3)
    panel = lambda row, col: page[6 + row * 206:6 + row * 206 + 200, (col + 1) * 6 + col * 200:(col + 1) * 206]
    for row in range(3):
        assert (panel(row, 0)[:-1] != 235).any(), row  # the truth's trunk (above the ground line)
        assert np.array_equal(panel(row, 0), panel(row, 2)), row
    # The clouds' cast shadows against the rendered ones: the oracle's (the truth dilated by
    # τ) match about as well as the truth's own; moved 5 m across the sun, far worse.
    def shadow_iou(d):
        sh = subprocess.run([sys.executable, str(script), "shadows", str(tiny_dataset), str(d)],
                            capture_output=True, text=True, timeout=120)
        assert sh.returncode == 0, sh.stderr
        m = re.search(r"shadow IoU median ([0-9.]+) \(truth ([0-9.]+)\)", sh.stdout)
        assert m, sh.stdout
        return float(m.group(1)), float(m.group(2))
    cloud, truth = shadow_iou(pred)
    assert truth > 0.3 and abs(cloud - truth) < 0.15, (cloud, truth)
    moved = tmp_path / "moved"
    moved.mkdir()
    for f in sorted(pred.glob("*.las")):
        las = laspy.read(f)
        rec = json.loads((tiny_dataset / "samples" / f.stem / "tree.json").read_text())
        sx, sy, _ = rec["suns"][0]["vector"]
        k = 5.0 / max(1e-9, (sx * sx + sy * sy) ** 0.5)
        las.x, las.y = np.asarray(las.x) - sy * k, np.asarray(las.y) + sx * k
        las.write(moved / f.name)
    assert shadow_iou(moved)[0] < cloud - 0.1
    # Where the clouds end below: lifted 2 m, every one hangs; the truth's own lower half
    # (the `lower` swap) stands on the truth's foot, also for the trees the lifted ones left
    # hanging.
    hanging = tmp_path / "hanging"
    hanging.mkdir()
    for f in sorted(pred.glob("*.las")):
        las = laspy.read(f)
        las.z = np.asarray(las.z) + 2.0
        las.write(hanging / f.name)

    def feet(d, *before):
        out = subprocess.run([sys.executable, str(script), "feet", str(tiny_dataset), str(d), *map(str, before)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return out.stdout

    # (The oracle's clouds, the truth dilated by τ, reach a little under the truth's foot.)
    assert re.search(r"^3 clouds: lowest point over the truth's, median 1\.[6-9]\d m; over 0\.5 m 3, over 1 m 3$",
                     feet(hanging), re.M), feet(hanging)
    stood = feet(tmp_path / "lower", hanging)
    assert "median 0.00 m; over 0.5 m 0, over 1 m 0" in stood, stood
    assert "3 trees that ended over 0.5 m up" in stood and "truth's, median 0.00 m" in stood, stood
    # The bare trunk's width: the truth's own points are the truth's trunk; widened twice
    # about the cloud's mean (the trunk within 1.5 m of its foot either way), twice its width.
    own_truth = tmp_path / "truth"
    own_truth.mkdir()
    for f in sorted(pred.glob("*.las")):
        shutil.copy(tiny_dataset / "samples" / f.stem / "gt.las", own_truth / f.name)
    subprocess.run([sys.executable, str(script), "widen", str(own_truth), str(tmp_path / "wide"), "2"],
                   check=True, timeout=120)

    def trunk(d):
        out = subprocess.run([sys.executable, str(script), "trunk", str(tiny_dataset), str(d)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0 and re.search(r"^[1-3] clouds with a bare trunk", out.stdout, re.M), out
        return out.stdout

    assert "cloud / truth 1.00" in trunk(own_truth) and "from the truth's: 0.000 m" in trunk(own_truth)
    assert "cloud / truth 2.00" in trunk(tmp_path / "wide"), trunk(tmp_path / "wide")

    # Where the crown starts (`quality::crown_base`'s rule): the truth's own points start
    # where the truth does; the clouds lifted 2 m, 2 m higher than the clouds.
    def bases(d):
        out = subprocess.run([sys.executable, str(script), "bases", str(tiny_dataset), str(d)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0 and out.stdout.startswith("3 clouds; where the crown starts"), out
        return re.search(r"^  all +3 +([0-9.]+) +([0-9.]+) +([0-9.]+) +([-+][0-9.]+)$", out.stdout, re.M)

    own, clouds, lifted_2m = bases(own_truth), bases(pred), bases(hanging)
    assert own and own.group(2) == own.group(3) and own.group(4) == "+0.00", own
    assert clouds and lifted_2m, (clouds, lifted_2m)
    assert abs(float(lifted_2m.group(3)) - float(clouds.group(3)) - 2.0) < 1e-9, (clouds, lifted_2m)
    # Where the truth's trunk foot lies from the apex and from the crown's centre.
    ft = subprocess.run([sys.executable, str(script), "foot", str(tiny_dataset)],
                        capture_output=True, text=True, timeout=120)
    assert ft.returncode == 0 and re.search(r"^\d+ samples with a bare trunk", ft.stdout, re.M), ft
    assert re.search(r"^median \d\.\d{3} / \d\.\d{3}, 90th percentile", ft.stdout, re.M), ft.stdout
    # Shadows lifted from the first test tree's ground: its shadowed ground pixels brighten,
    # its lit ones stay; every other file is the dataset's own.
    lifted = tmp_path / "no-shadow"
    subprocess.run([sys.executable, str(ROOT / "trainer" / "scripts" / "no_shadow.py"), str(tiny_dataset),
                    str(lifted), "13", "1"], check=True, timeout=120)
    before = np.asarray(Image.open(tiny_dataset / "samples" / "00013" / "ortho_00.png").convert("RGB")).astype(int)
    after = np.asarray(Image.open(lifted / "samples" / "00013" / "ortho_00.png").convert("RGB")).astype(int)
    lit = np.asarray(Image.open(tiny_dataset / "samples" / "00013" / "shadow_00.png"))
    assert not (lifted / "samples" / "00013" / "ortho_00.png").is_symlink()
    assert (lifted / "samples" / "00014" / "ortho_00.png").is_symlink()
    assert (after[lit == 255] == before[lit == 255]).all()
    dark = lit < 64
    assert dark.any() and after[dark].sum() > 1.2 * before[dark].sum()
    run("eval", "--data", lifted, "--clouds", pred, "--test-trees", 3)


def test_clouds_heights_and_reshare_follow_the_truths_height_bands(tiny_dataset, tmp_path):
    """clouds.py heights and reshare (docs/evaluation.md, "Where the points lie in height"): a
    cloud piled at the crown's top reads as top-heavy, and resampled to the truth's shares it
    comes nearer to them, on the sample's own crown top (the DSM's highest crown cell)."""
    script = ROOT / "trainer" / "scripts" / "clouds.py"
    heavy = tmp_path / "heavy"
    heavy.mkdir()
    rng = np.random.default_rng(4)
    for i in range(13, 16):  # the 3 test trees
        sample = tiny_dataset / "samples" / f"{i:05d}"
        gt = laspy.read(sample / "gt.las")
        keep = rng.random(len(gt.points)) < np.where(gt.z > 0.7 * gt.z.max(), 1.0, 0.3)
        gt.points = gt.points[keep]
        gt.write(heavy / f"{i:05d}.las")
    p = subprocess.run([sys.executable, str(script), "heights", str(tiny_dataset), str(heavy)],
                       capture_output=True, text=True, check=True, timeout=300)
    top = [float(v) for v in re.search(r"^all +3 +(.*?)   mean", p.stdout, re.M).group(1).split()]
    assert len(top) == 10 and top[-1] > 0.3 and min(top[:5]) < -0.3, p.stdout
    mean_of = lambda text: float(re.search(r"^all .*mean \|\.\| ([0-9.]+)", text, re.M).group(1))
    before = mean_of(p.stdout)
    out = tmp_path / "reshared"
    p = subprocess.run([sys.executable, str(script), "reshare", str(tiny_dataset), str(heavy), str(out), "truth"],
                       capture_output=True, text=True, check=True, timeout=300)
    assert "3 clouds resampled; mean |predicted − true share| 0.0000" in p.stdout, p.stdout
    p = subprocess.run([sys.executable, str(script), "heights", str(tiny_dataset), str(out)],
                       capture_output=True, text=True, check=True, timeout=300)
    # Thinning can only take points away: the under-filled bands stay under, the top comes
    # down to its share.
    after = [float(v) for v in re.search(r"^all +3 +(.*?)   mean", p.stdout, re.M).group(1).split()]
    assert mean_of(p.stdout) < 0.7 * before and after[-1] < 0.5 * top[-1], p.stdout
    for f in sorted(heavy.glob("*.las")):
        assert len(laspy.read(out / f.name).points) < len(laspy.read(f).points)
    run("eval", "--data", tiny_dataset, "--clouds", out, "--test-trees", 3)
    # The predictors that see only the inputs run too (species and neighbours' means).
    for how in ("species", "knn"):
        subprocess.run([sys.executable, str(script), "reshare", str(tiny_dataset), str(heavy),
                        str(tmp_path / how), how], check=True, timeout=300)
        assert len(list((tmp_path / how).glob("*.las"))) == 3


def test_clouds_grids_reports_how_far_the_rasters_differ_from_the_footprint(tiny_dataset):
    """clouds.py grids (docs/evaluation.md, "The training crowns where the rasters lie"): the
    figures it prints are the samples' own, recomputed here from their tree.json files."""
    script = ROOT / "trainer" / "scripts" / "clouds.py"
    p = subprocess.run([sys.executable, str(script), "grids", str(tiny_dataset)],
                       capture_output=True, text=True, check=True)
    recs = [json.loads(f.read_text()) for f in sorted(tiny_dataset.glob("samples/*/tree.json"))]
    worst = max(abs(r["dsm_px"] * r["dsm_res_m"] / r["footprint_m"] - 1) for r in recs)
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 3 and all(f"over {len(recs)} samples" in l for l in lines), p.stdout
    assert f"max {worst:.4f}" in lines[0], (worst, lines[0])
    # Half a 1 m cell over a footprint of at least 10 m: never more than 5 %.
    assert 0 <= worst <= 0.05


def test_fit_sets_the_dropout_on_trained_weights(tiny_dataset, tmp_path):
    """fit --dropout trains at another rate than the preset's, from weights trained at the
    preset's (no weight depends on it), and writes the rate into the weights' config;
    a rate outside [0, 1) is refused (docs/evaluation.md, "The regularisers off")."""
    first = tmp_path / "first"
    run("fit", *tiny_fit_args(tiny_dataset, first))
    assert json.loads((first / "best" / "config.json").read_text())["dropout"] == 0.0
    again = tmp_path / "again"
    p = run("fit", *tiny_fit_args(tiny_dataset, again), "--dropout", "0.2", "--weight-decay", "0",
            "--init", first / "best")
    assert "finished 1 epochs" in p.stdout
    assert json.loads((again / "best" / "config.json").read_text())["dropout"] == 0.2
    p = run("eval", "--data", tiny_dataset, "--weights", again / "best", "--test-trees", 3)
    assert "| network" in p.stdout
    bad = run("fit", *tiny_fit_args(tiny_dataset, tmp_path / "bad"), "--dropout", "1", ok=False)
    assert bad.returncode != 0 and "--dropout 1" in bad.stderr, bad.stderr


def test_resume_continues_a_run_with_its_own_options(tiny_dataset, tmp_path):
    """resume reads the options a run was started with from its checkpoint: more epochs
    without retyping a flag, the options otherwise unchanged, the epochs' weights still
    kept; a folder without a checkpoint is refused, naming it."""
    out = tmp_path / "run"
    run("fit", *tiny_fit_args(tiny_dataset, out), "--weight-decay", "0", "--tau", "0.03",
        "--dropout", "0", "--lr", "3e-4", "--keep-epochs")
    saved = json.loads((out / "checkpoint" / "options.json").read_text())
    p = run("resume", "--data", tiny_dataset, "--out", out, "--epochs", 2)
    assert "finished 2 epochs" in p.stdout, p.stdout
    assert len((out / "log.csv").read_text().splitlines()) == 3
    after = json.loads((out / "checkpoint" / "options.json").read_text())
    assert after["epochs"] == 2 and after["tau"] == 0.03 and after["weight_decay"] == 0.0
    assert {**after, "epochs": saved["epochs"]} == saved
    assert (out / "epochs" / "002" / "model.safetensors").exists()
    # fit --resume with the same flags goes on from there, as before.
    args = tiny_fit_args(tiny_dataset, out, "--weight-decay", "0", "--tau", "0.03", "--dropout", "0",
                         "--lr", "3e-4", "--resume")
    args[args.index("--epochs") + 1] = "3"
    assert "finished 3 epochs" in run("fit", *args).stdout
    none = run("resume", "--data", tiny_dataset, "--out", tmp_path / "nothing", ok=False)
    assert none.returncode != 0 and "no checkpoint to continue" in none.stderr, none.stderr
    assert str(tmp_path / "nothing") in none.stderr


def test_a_run_at_another_crop_side_and_the_mean_of_its_epochs(tiny_dataset, tmp_path):
    """fit --crop-px trains on crops of another side, from weights made at the preset's;
    average_weights.py writes the mean of kept epochs as weights eval loads
    (docs/evaluation.md, "A finer crop, and longer training")."""
    first = tmp_path / "first"
    args = tiny_fit_args(tiny_dataset, first, "--keep-epochs")
    args[args.index("--epochs") + 1] = "2"
    run("fit", *args)
    assert json.loads((first / "epochs" / "002" / "config.json").read_text())["image_px"] == 32
    wider = tmp_path / "wider"
    p = run("fit", *tiny_fit_args(tiny_dataset, wider), "--crop-px", "48",
            "--init", first / "epochs" / "002")
    assert "finished 1 epochs" in p.stdout
    assert json.loads((wider / "best" / "config.json").read_text())["image_px"] == 48
    bad = run("fit", *tiny_fit_args(tiny_dataset, tmp_path / "bad"), "--crop-px", "16", ok=False)
    assert bad.returncode != 0 and "--crop-px 16" in bad.stderr and "32–1024" in bad.stderr, bad.stderr
    # The mean of the two epochs, read back with safetensors' own reader.
    mean = tmp_path / "mean"
    subprocess.run([sys.executable, str(ROOT / "trainer" / "scripts" / "average_weights.py"), str(mean),
                    str(first / "epochs" / "001"), str(first / "epochs" / "002")],
                   check=True, capture_output=True, text=True, timeout=60)
    a, b, m = (load_file(str(d / "model.safetensors"))
               for d in [first / "epochs" / "001", first / "epochs" / "002", mean])
    assert set(m) == set(a) and any(not np.array_equal(a[k], b[k]) for k in a)
    for k in a:
        assert np.allclose(m[k], (a[k].astype(np.float64) + b[k]) / 2, atol=1e-6), k
    p = run("eval", "--data", tiny_dataset, "--weights", mean, "--test-trees", 3)
    assert "| network" in p.stdout
    # Weights of another network are refused.
    other = subprocess.run([sys.executable, str(ROOT / "trainer" / "scripts" / "average_weights.py"),
                            str(tmp_path / "mixed"), str(first / "epochs" / "001"), str(wider / "best")],
                           capture_output=True, text=True, timeout=60)
    assert other.returncode != 0 and "different networks" in other.stderr, other.stderr
