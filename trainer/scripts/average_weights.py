#!/usr/bin/env python3
"""The mean of several weights folders of one network (each epoch's `config.json` +
`model.safetensors`, e.g. a run's `epochs/NNN` from `fit --keep-epochs`): stochastic weight
averaging over a run's plateau, written as a weights folder that `treeon-train eval` and
`treeon serve --model` load.

    average_weights.py OUT IN [IN ...]

Every tensor of the folders must have the same name and shape (burn writes F32); the
BatchNorm running statistics are averaged like the weights. OUT gets the first folder's
config.json and safetensors metadata. docs/evaluation.md ("A finer crop, and longer
training") has the result. Needs numpy and safetensors (tests/requirements.txt).
"""

import json
import os
import shutil
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file


def main(argv):
    if len(argv) < 2:
        sys.exit(__doc__)
    out, ins = argv[0], argv[1:]
    configs = [json.load(open(os.path.join(d, "config.json"))) for d in ins]
    if any(c != configs[0] for c in configs):
        sys.exit("the folders hold different networks (config.json differs)")
    files = [os.path.join(d, "model.safetensors") for d in ins]
    read_all = [load_file(f) for f in files]
    first = read_all[0]
    for d, t in zip(ins, read_all):
        if {k: v.shape for k, v in t.items()} != {k: v.shape for k, v in first.items()}:
            sys.exit(f"{d}: its tensors differ in name or shape from {ins[0]}'s")
    mean = {k: np.mean([t[k] for t in read_all], axis=0, dtype=np.float64).astype(np.float32)
            for k in first}
    with safe_open(files[0], "np") as f:
        metadata = f.metadata()
    os.makedirs(out, exist_ok=True)
    shutil.copy(os.path.join(ins[0], "config.json"), os.path.join(out, "config.json"))
    save_file(mean, os.path.join(out, "model.safetensors"), metadata=metadata)
    print(f"{out}: the mean of {len(ins)} weights folders ({len(mean)} tensors)")


if __name__ == "__main__":
    main(sys.argv[1:])
