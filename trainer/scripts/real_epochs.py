"""Each kept epoch of a training run (`treeon-train fit --keep-epochs`) on real imagery:
`treeon quality-eval` on kootenay's orthophoto and crown height model, beside the epoch's
validation loss, to choose an epoch by real crowns rather than by the synthetic loss.

    python3 trainer/scripts/real_epochs.py RUN_DIR [--bin target/release/treeon]
        [--real $TREEON_REAL_DATA] [--out target/real-epochs/RUN] [--epochs 1,2,5]
        [--spread CELLS,MIN_P]

Prints one markdown row per epoch (top-view IoU medians over all and the isolated trees,
the share of points more than 0.5 m above the surface, the isolated crowns that narrow
upwards: quality-eval's summary.md figures) and writes the table to OUT/epochs.md. An epoch
evaluated before with the same weights and settings (OUT/NNN/weights.sha256) is not run
again. `--spread` reconstructs with another top-K spread than the engine's (quality-eval's
flag); its results go to their own folder (target/real-epochs/RUN-spread-CELLS-MIN_P).
"""

import argparse
import csv
import hashlib
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path


def summary(trees_csv):
    """quality-eval's summary of its trees.csv: medians of the finite values, the share of
    all points above the surface (weighted by each tree's points)."""
    rows = list(csv.DictReader(open(trees_csv)))
    iso = [r for r in rows if r["isolated"] == "true"]

    def med(rs, k):
        values = [float(r[k]) for r in rs if math.isfinite(float(r[k]))]
        return statistics.median(values) if values else float("nan")

    points = sum(int(r["points"]) for r in rows)
    above = sum(int(r["points"]) * float(r["above_share"]) for r in rows)
    return {
        "n": len(rows),
        "iou": med(rows, "top_iou"),
        "n_iso": len(iso),
        "iou_iso": med(iso, "top_iou"),
        "above": above / points if points else float("nan"),
        "narrow_iso": sum(float(r["profile_slope"]) < 0 for r in iso),
    }


def weights_hash(epoch_dir):
    h = hashlib.sha256()
    for name in ["config.json", "model.safetensors"]:
        h.update((epoch_dir / name).read_bytes())
    return h.hexdigest()


def val_losses(run):
    log = run / "log.csv"
    if not log.exists():
        return {}
    rows = list(csv.DictReader(open(log)))
    key = next(k for k in rows[0] if k.startswith("val")) if rows else None
    return {int(r["epoch"]): float(r[key]) for r in rows} if key else {}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--bin", default="target/release/treeon")
    ap.add_argument("--real", default=os.environ.get("TREEON_REAL_DATA", "../shared/data/real"))
    ap.add_argument("--out", type=Path)
    ap.add_argument("--epochs", help="only these epochs (comma-separated)")
    ap.add_argument("--spread", help="quality-eval's --spread CELLS,MIN_P [default: the engine's]")
    args = ap.parse_args()
    # quality-eval's flags beyond the engine's defaults: passed on, stamped, titled, and
    # given their own folder.
    setting = f" --spread {args.spread}" if args.spread else ""
    suffix = f"-spread-{args.spread.replace(',', '-')}" if args.spread else ""
    out = args.out or Path("target/real-epochs") / (args.run.name + suffix)
    kootenay = Path(args.real) / "kootenay"
    if not (kootenay / "kootenayOrtho.tif").exists():
        sys.exit(f"{kootenay}: no kootenay data (set TREEON_REAL_DATA or --real)")
    epochs = sorted((args.run / "epochs").glob("[0-9][0-9][0-9]"))
    if args.epochs:
        wanted = {int(e) for e in args.epochs.split(",")}
        epochs = [e for e in epochs if int(e.name) in wanted]
    if not epochs:
        sys.exit(f"{args.run}/epochs holds no epoch: train with --keep-epochs")
    val = val_losses(args.run)
    lines = [
        f"Run {args.run}, kootenay (`treeon quality-eval`{setting}, all segmented trees):",
        "",
        "| epoch | validation loss | top-view IoU, all (n) | isolated (n) | > 0.5 m above | isolated narrowing upwards |",
        "|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)
    for e in epochs:
        dest = out / e.name
        digest = weights_hash(e) + setting.replace("--", "")
        stamp = dest / "weights.sha256"
        if not (dest / "trees.csv").exists() or not stamp.exists() or stamp.read_text() != digest:
            cmd = [args.bin, "quality-eval", "--orthophoto", str(kootenay / "kootenayOrtho.tif"),
                   "--chm", str(kootenay / "kootenayCHM.tif"), "--max-crown-radius", "6",
                   "--model", str(e), "--out", str(dest)]
            cmd += setting.split()
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                sys.exit(f"{' '.join(cmd)} failed:\n{p.stderr[:3000]}")
            stamp.write_text(digest)
        s = summary(dest / "trees.csv")
        v = val.get(int(e.name))
        row = (f"| {int(e.name)} | {v:.4f} | " if v is not None else f"| {int(e.name)} | — | ") + (
            f"{s['iou']:.3f} ({s['n']}) | {s['iou_iso']:.3f} ({s['n_iso']}) | {100 * s['above']:.2f} % | "
            f"{s['narrow_iso']} of {s['n_iso']} |")
        print(row, flush=True)
        lines.append(row)
    out.mkdir(parents=True, exist_ok=True)
    (out / "epochs.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
