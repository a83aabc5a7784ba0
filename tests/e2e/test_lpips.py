"""Real LPIPS from a user's weights file: `treeon-train lpips` against an independent numpy
implementation of LPIPS (AlexNet, v0.1) on random weights, and `treeon-train fit --lpips`.

The weights here are random (the pretrained ones cannot be downloaded here); the formula is
the `lpips` package's: ScalingLayer, torchvision AlexNet `features` tapped after its five
ReLUs, channel-unit normalisation, squared difference, non-negative 1×1 lin layers, spatial
mean, sum over the taps.
"""

import hashlib
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view
from PIL import Image
from safetensors.numpy import load_file, save_file

ROOT = Path(__file__).resolve().parents[2]
TRAIN = Path(os.environ.get("TREEON_TRAIN_BIN", ROOT / "target" / "debug" / "treeon-train"))

# (torchvision features index, out, in, kernel, stride, padding, max-pool 3/2 before)
LAYERS = [(0, 64, 3, 11, 4, 2, False), (3, 192, 64, 5, 1, 2, True), (6, 384, 192, 3, 1, 1, True),
          (8, 256, 384, 3, 1, 1, False), (10, 256, 256, 3, 1, 1, False)]
SHIFT = np.array([-0.030, -0.088, -0.188])
SCALE = np.array([0.458, 0.448, 0.450])


def run(*args, ok=True):
    p = subprocess.run([str(TRAIN), *map(str, args)], capture_output=True, text=True, timeout=600)
    if ok:
        assert p.returncode == 0, p.stderr
    return p


def random_weights(seed=0):
    rng = np.random.default_rng(seed)
    w = {}
    for i, (idx, out, inp, k, *_rest) in enumerate(LAYERS):
        bound = np.sqrt(3.0 / (inp * k * k))
        w[f"features.{idx}.weight"] = rng.uniform(-bound, bound, (out, inp, k, k)).astype(np.float32)
        w[f"features.{idx}.bias"] = rng.uniform(-0.1, 0.1, out).astype(np.float32)
        w[f"lin{i}.model.1.weight"] = rng.uniform(0.0, 0.1, (1, out, 1, 1)).astype(np.float32)
    return w


def conv2d(x, w, b, stride, pad):
    """x [C, H, W], w [O, C, k, k]: im2col by a sliding window, then one einsum."""
    k = w.shape[-1]
    xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad)))
    cols = sliding_window_view(xp, (k, k), axis=(1, 2))[:, ::stride, ::stride]  # [C, H', W', k, k]
    return np.einsum("chwij,ocij->ohw", cols, w) + b[:, None, None]


def max_pool(x, k=3, s=2):
    return sliding_window_view(x, (k, k), axis=(1, 2))[:, ::s, ::s].max(axis=(-2, -1))


def taps(x, w):
    h = (x - SHIFT[:, None, None]) / SCALE[:, None, None]
    out = []
    for idx, _o, _i, _k, stride, pad, pool in LAYERS:
        if pool:
            h = max_pool(h)
        h = np.maximum(conv2d(h, w[f"features.{idx}.weight"].astype(np.float64),
                              w[f"features.{idx}.bias"].astype(np.float64), stride, pad), 0.0)
        out.append(h)
    return out


def lpips_reference(a, b, w):
    """LPIPS of two [3, H, W] images in [-1, 1], in float64."""
    total = 0.0
    for i, (fa, fb) in enumerate(zip(taps(a, w), taps(b, w))):
        na = fa / (np.sqrt((fa ** 2).sum(axis=0, keepdims=True)) + 1e-10)
        nb = fb / (np.sqrt((fb ** 2).sum(axis=0, keepdims=True)) + 1e-10)
        lin = w[f"lin{i}.model.1.weight"].astype(np.float64).reshape(-1, 1, 1)
        total += (lin * (na - nb) ** 2).sum(axis=0).mean()
    return total


def as_input(px):
    """uint8 [H, W, 3] or [H, W] → [3, H, W] in [-1, 1], grey replicated."""
    x = px.astype(np.float64) / 255.0
    if x.ndim == 2:
        x = np.repeat(x[:, :, None], 3, axis=2)
    return x.transpose(2, 0, 1) * 2 - 1


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("lpips") / "alex.safetensors"
    save_file(random_weights(), str(path))
    return path


def test_the_reference_implementation_is_sane(weights):
    # Zero for equal images, symmetric, positive otherwise.
    w = load_file(str(weights))
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-1, 1, (2, 3, 40, 40))
    assert lpips_reference(a, a, w) == 0.0
    d = lpips_reference(a, b, w)
    assert d > 0 and abs(d - lpips_reference(b, a, w)) < 1e-12 * d
    # AlexNet's tap sizes at 64 px: 15, 7, 3, 3, 3.
    assert [t.shape[1:] for t in taps(np.zeros((3, 64, 64)), w)] == [(15, 15), (7, 7), (3, 3), (3, 3), (3, 3)]


@pytest.mark.parametrize("size,mode", [((64, 64), "RGB"), ((48, 40), "RGB"), ((64, 64), "L")])
def test_treeon_train_lpips_matches_the_numpy_reference(weights, tmp_path, size, mode):
    rng = np.random.default_rng(size[0] * 1000 + size[1] + (mode == "L"))
    shape = (size[0], size[1], 3) if mode == "RGB" else size
    px = [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(2)]
    # Smooth-ish images too, not only noise: b is a blurred, shifted copy of a.
    px[1] = ((px[0].astype(np.int32) + np.roll(px[0], 3, axis=1).astype(np.int32)) // 2).astype(np.uint8)
    paths = []
    for name, p in zip("ab", px):
        paths.append(tmp_path / f"{name}.png")
        Image.fromarray(p, mode).save(paths[-1])
    want = lpips_reference(as_input(px[0]), as_input(px[1]), load_file(str(weights)))
    got = float(run("lpips", "--weights", weights, *paths).stdout.strip())
    assert want > 1e-3
    assert abs(got - want) <= 1e-4 * want, (got, want)
    # Equal images: 0.
    assert float(run("lpips", "--weights", weights, paths[0], paths[0]).stdout.strip()) == 0.0


def test_grey_images_are_replicated(weights, tmp_path):
    rng = np.random.default_rng(7)
    g = [rng.integers(0, 256, (40, 40), dtype=np.uint8) for _ in range(2)]
    grey, rgb = [], []
    for i, p in enumerate(g):
        grey.append(tmp_path / f"g{i}.png")
        Image.fromarray(p, "L").save(grey[-1])
        rgb.append(tmp_path / f"c{i}.png")
        Image.fromarray(np.repeat(p[:, :, None], 3, axis=2), "RGB").save(rgb[-1])
    a = run("lpips", "--weights", weights, *grey).stdout.strip()
    b = run("lpips", "--weights", weights, *rgb).stdout.strip()
    # The same distance; printed floats may differ in the last digit (two code paths).
    assert abs(float(a) - float(b)) <= 1e-6 * max(1.0, abs(float(b))) and float(a) > 0, (a, b)


def test_bad_inputs_are_clear_errors(weights, tmp_path):
    rng = np.random.default_rng(3)
    for name, size in [("a", (64, 64)), ("b", (48, 64)), ("s", (20, 20))]:
        Image.fromarray(rng.integers(0, 256, size, dtype=np.uint8), "L").save(tmp_path / f"{name}.png")
    p = run("lpips", "--weights", weights, tmp_path / "a.png", tmp_path / "b.png", ok=False)
    assert p.returncode != 0 and "one size" in p.stderr, p.stderr
    p = run("lpips", "--weights", weights, tmp_path / "s.png", tmp_path / "s.png", ok=False)
    assert p.returncode != 0 and "at least 31 px" in p.stderr, p.stderr
    w = random_weights()
    del w["lin3.model.1.weight"]
    broken = tmp_path / "broken.safetensors"
    save_file(w, str(broken))
    p = run("lpips", "--weights", broken, tmp_path / "a.png", tmp_path / "a.png", ok=False)
    assert p.returncode != 0 and str(broken) in p.stderr and "`lin3.model.1.weight` is missing" in p.stderr, p.stderr
    w = random_weights()
    w["features.3.weight"] = np.ascontiguousarray(w["features.3.weight"][:, :32])
    save_file(w, str(broken))
    p = run("lpips", "--weights", broken, tmp_path / "a.png", tmp_path / "a.png", ok=False)
    assert p.returncode != 0 and "`features.3.weight` has shape [192, 32, 5, 5], expected [192, 64, 5, 5]" in p.stderr, p.stderr


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("lpipsfit") / "d"
    run("synth", "--trees", 16, "--suns", 2, "--points", 800, "--dsm-points", 300, "--out", out)
    return out


def fit_args(data, out, *extra):
    return ["--data", data, "--out", out, "--preset", "tiny", "--epochs", "1", "--batch", "4",
            "--queries", "256", "--splat-points", "64", "--image-size", "32", "--test-trees", "3",
            "--val-limit", "4", *extra]


def test_fit_with_lpips_trains_records_it_and_resume_checks_it(weights, tiny_dataset, tmp_path):
    out = tmp_path / "run"
    p = run("fit", *fit_args(tiny_dataset, out), "--lpips", weights)
    assert "finished 1 epochs" in p.stdout
    rows = (out / "log.csv").read_text().splitlines()
    vals = dict(zip(rows[0].split(","), rows[1].split(",")))
    for k in ["total", "shadow", "silhouette"]:
        for part in ["train", "val"]:
            v = float(vals[f"{part}_{k}"])
            assert np.isfinite(v) and v > 0, (k, part, v)
    opts = json.loads((out / "checkpoint" / "options.json").read_text())
    rec = opts["perceptual"]["lpips"]
    assert rec["path"] == str(weights.resolve())
    assert rec["sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    # The frozen LPIPS weights are not part of the network's checkpoint or best weights.
    for f in [out / "checkpoint" / "network.safetensors", out / "best" / "model.safetensors"]:
        keys = load_file(str(f)).keys()
        assert keys and not any(k.startswith(("features.", "lin", "net.slice")) for k in keys), sorted(keys)[:5]
    # Resuming with the substitute instead is refused, as any other changed option.
    p = run("fit", *fit_args(tiny_dataset, out), "--resume", ok=False)
    assert p.returncode != 0 and "other options" in p.stderr, p.stderr
    # The same file named by a relative path from elsewhere is the same option.
    rel = os.path.relpath(weights, tmp_path)
    p = subprocess.run([str(TRAIN), "fit", *map(str, fit_args(tiny_dataset, out)), "--lpips", rel, "--resume"],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert p.returncode == 0 and "finished 1 epochs" in p.stdout, p.stderr
    # The substitute's run records it, and resuming it with --lpips is refused.
    sub = tmp_path / "sub"
    run("fit", *fit_args(tiny_dataset, sub))
    assert json.loads((sub / "checkpoint" / "options.json").read_text())["perceptual"] == "substitute"
    p = run("fit", *fit_args(tiny_dataset, sub), "--lpips", weights, "--resume", ok=False)
    assert p.returncode != 0 and "other options" in p.stderr, p.stderr
    # The losses differ: LPIPS is in use.
    sub_vals = dict(zip(*[r.split(",") for r in (sub / "log.csv").read_text().splitlines()[:2]]))
    assert sub_vals["train_silhouette"] != vals["train_silhouette"]


def test_fit_refuses_lpips_on_images_alexnet_cannot_take(weights, tiny_dataset, tmp_path):
    args = fit_args(tiny_dataset, tmp_path / "small")
    args[args.index("--image-size") + 1] = "24"
    p = run("fit", *args, "--lpips", weights, ok=False)
    assert p.returncode != 0 and "at least 31 px" in p.stderr, p.stderr
