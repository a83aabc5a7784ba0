#!/usr/bin/env python3
"""Writes the LPIPS weights file that `treeon-train fit --lpips` and `treeon-train lpips` read.

LPIPS (Zhang et al. 2018) needs torchvision's pretrained AlexNet and the `lpips` package's
learned linear layers; neither can be downloaded where treeon is developed, so the user
makes this file once, on a machine with

    pip install torch torchvision lpips safetensors

and runs

    python trainer/scripts/lpips_weights.py lpips_alex_v0.1.safetensors

(`lpips.LPIPS(net='alex', version='0.1')` downloads torchvision's AlexNet weights on first use
and ships its own lin layers). The file holds f32 tensors under torchvision's names,
`features.{0,3,6,8,10}.{weight,bias}`, and lpips' `lin{0..4}.model.1.weight`; nothing else
(the ScalingLayer's constants are built into treeon). Not run in CI: there is no torch there.
"""

import argparse
import sys

# lpips' AlexNet wrapper keeps torchvision's `features` indices inside five slices:
# net.slice1.0 = features.0, net.slice2.3 = features.3, … net.slice5.10 = features.10.
CONVS = [0, 3, 6, 8, 10]
CHANNELS = [64, 192, 384, 256, 256]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="the safetensors file to write")
    ap.add_argument("--check", metavar="DIR",
                    help="also write two random 64 px PNGs into DIR and print their LPIPS as "
                         "the lpips package computes it, to compare with "
                         "`treeon-train lpips --weights OUT DIR/a.png DIR/b.png`")
    args = ap.parse_args()

    import lpips
    import torch
    from safetensors.torch import save_file

    model = lpips.LPIPS(net="alex", version="0.1", verbose=False).eval()
    sd = model.state_dict()
    out = {}
    for slice_no, idx in enumerate(CONVS, start=1):
        for what in ("weight", "bias"):
            out[f"features.{idx}.{what}"] = sd[f"net.slice{slice_no}.{idx}.{what}"]
    for i, c in enumerate(CHANNELS):
        w = sd[f"lin{i}.model.1.weight"]
        assert tuple(w.shape) == (1, c, 1, 1), (i, tuple(w.shape))
        out[f"lin{i}.model.1.weight"] = w
    # Own, contiguous f32 copies: safetensors refuses tensors that share storage (lpips
    # registers its lin layers twice, as lin0… and lins.0…).
    out = {k: v.detach().to(torch.float32).clone().contiguous() for k, v in out.items()}
    save_file(out, args.out, metadata={"source": "lpips.LPIPS(net='alex', version='0.1')"})
    print(f"wrote {args.out} ({len(out)} tensors)")

    if args.check:
        import os

        import numpy as np
        from PIL import Image  # torchvision's dependency

        os.makedirs(args.check, exist_ok=True)
        rng = np.random.default_rng(0)
        tensors = []
        for name in ("a", "b"):
            px = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
            Image.fromarray(px, "RGB").save(os.path.join(args.check, f"{name}.png"))
            t = torch.from_numpy(px.astype(np.float32) / 255.0).permute(2, 0, 1)[None]
            tensors.append(t * 2 - 1)
        with torch.no_grad():
            d = model(*tensors).item()
        print(f"LPIPS({args.check}/a.png, {args.check}/b.png) = {d:.6f}")


if __name__ == "__main__":
    sys.exit(main())
