#!/usr/bin/env python3
"""A copy of a synthetic dataset whose first-sun orthophotos have no cast shadow on the
ground: what the network reads from the shadow, measured by evaluating it on both.

    no_shadow.py DATA OUT FIRST COUNT

Samples FIRST .. FIRST + COUNT − 1 get a new `ortho_00.png`: each ground pixel (dsm.tif
under 1 m) relit by the generator's own shading (synth/src/scene.rs `shade`: albedo ×
(SKY + 0.78 cos_sun × lit), with lit from the sample's `shadow_00.png`) as if lit were 1;
the trees' own pixels are kept. Every other file is a link to DATA's. Then

    treeon-train eval --data OUT --test-trees N --limit COUNT --weights W

against the same command on DATA (with FIRST the first test sample, so that --limit COUNT
evaluates exactly the relit trees). docs/evaluation.md ("What keeps COV and F1 under their
bars") has the result. Needs numpy and Pillow (tests/requirements.txt).
"""

import json
import os
import sys

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from clouds import visible_ground  # noqa: E402

# synth/src/scene.rs: shade().
SKY = np.array([0.34, 0.37, 0.44])
DIRECT = 0.78


def link(src, dst):
    if not os.path.lexists(dst):
        os.symlink(os.path.abspath(src), dst)


def relit(sample):
    t = json.load(open(os.path.join(sample, "tree.json")))
    ortho = np.asarray(Image.open(os.path.join(sample, t["suns"][0]["ortho"])).convert("RGB")).astype(float)
    lit = np.asarray(Image.open(os.path.join(sample, t["suns"][0]["shadow"]))).astype(float) / 255.0
    ground = visible_ground(sample, t, ortho.shape[0])
    cos_sun = t["suns"][0]["vector"][2]  # the ground's normal is close to vertical
    gain = (SKY + DIRECT * cos_sun) / (SKY + DIRECT * cos_sun * lit[..., None])
    out = np.where(ground[..., None], ortho * gain, ortho)
    return Image.fromarray(np.clip(out + 0.5, 0, 255).astype(np.uint8)), t["suns"][0]["ortho"]


def main(argv):
    if len(argv) != 4:
        sys.exit(__doc__)
    data, out, first, count = argv[0], argv[1], int(argv[2]), int(argv[3])
    real_data = os.path.realpath(data)
    if os.path.realpath(out) == real_data or os.path.realpath(out).startswith(real_data + os.sep):
        sys.exit(f"{out}: inside {data}; the copy must not write into the dataset")
    os.makedirs(os.path.join(out, "samples"), exist_ok=True)
    if os.path.islink(os.path.join(out, "samples")):
        sys.exit(f"{out}/samples is a link; the copy must not write through it")
    for f in os.listdir(data):
        if f != "samples":
            link(os.path.join(data, f), os.path.join(out, f))
    for name in sorted(os.listdir(os.path.join(data, "samples"))):
        if not name.isdigit():
            continue  # not a finished sample (synth's partial folders)
        src, dst = os.path.join(data, "samples", name), os.path.join(out, "samples", name)
        os.makedirs(dst, exist_ok=True)
        changed = None
        if first <= int(name) < first + count:
            image, changed = relit(src)
            path = os.path.join(dst, changed)
            if os.path.islink(path):  # never write through a link into DATA
                os.remove(path)
            image.save(path)
        for f in os.listdir(src):
            if f == changed:
                continue
            path = os.path.join(dst, f)
            if os.path.exists(path) and not os.path.islink(path):
                os.remove(path)  # relit by an earlier run with another range
            link(os.path.join(src, f), path)


if __name__ == "__main__":
    main(sys.argv[1:])
