#!/usr/bin/env python3
"""The mean of several weights folders of one network (each epoch's `config.json` +
`model.safetensors`, e.g. a run's `epochs/NNN` from `fit --keep-epochs`): stochastic weight
averaging over a run's plateau, written as a weights folder that `treeon-train eval` and
`treeon serve --model` load.

    average_weights.py OUT IN [IN ...]

Every tensor of the folders must have the same name, shape and dtype (F32, as burn writes
them); the BatchNorm running statistics are averaged like the weights. OUT gets the first
folder's config.json. docs/evaluation.md ("A finer crop, and longer training") has the
result. Needs numpy (tests/requirements.txt).
"""

import json
import os
import shutil
import struct
import sys

import numpy as np


def read(path):
    """A safetensors file: (header, {name: array})."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    tensors = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        if t["dtype"] != "F32":
            sys.exit(f"{path}: {name} is {t['dtype']}, only F32 tensors are averaged")
        start, end = t["data_offsets"]
        tensors[name] = np.frombuffer(data[start:end], np.float32).reshape(t["shape"])
    return header, tensors


def write(path, metadata, tensors):
    header = {"__metadata__": metadata} if metadata else {}
    offset, blobs = 0, []
    for name, t in tensors.items():
        b = np.ascontiguousarray(t, np.float32).tobytes()
        header[name] = {"dtype": "F32", "shape": list(t.shape), "data_offsets": [offset, offset + len(b)]}
        offset += len(b)
        blobs.append(b)
    j = json.dumps(header, separators=(",", ":")).encode()
    j += b" " * (-len(j) % 8)  # the data starts 8-byte aligned
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(j)))
        f.write(j)
        for b in blobs:
            f.write(b)


def main(argv):
    if len(argv) < 2:
        sys.exit(__doc__)
    out, ins = argv[0], argv[1:]
    configs = [json.load(open(os.path.join(d, "config.json"))) for d in ins]
    if any(c != configs[0] for c in configs):
        sys.exit("the folders hold different networks (config.json differs)")
    read_all = [read(os.path.join(d, "model.safetensors")) for d in ins]
    header, first = read_all[0]
    for d, (_, t) in zip(ins, read_all):
        if {k: v.shape for k, v in t.items()} != {k: v.shape for k, v in first.items()}:
            sys.exit(f"{d}: its tensors differ in name or shape from {ins[0]}'s")
    mean = {k: np.mean([t[k] for _, t in read_all], axis=0, dtype=np.float64).astype(np.float32)
            for k in first}
    os.makedirs(out, exist_ok=True)
    shutil.copy(os.path.join(ins[0], "config.json"), os.path.join(out, "config.json"))
    write(os.path.join(out, "model.safetensors"), header.get("__metadata__"), mean)
    print(f"{out}: the mean of {len(ins)} weights folders ({len(mean)} tensors)")


if __name__ == "__main__":
    main(sys.argv[1:])
