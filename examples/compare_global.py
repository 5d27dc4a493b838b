"""Global solves of two models on the same verification rows, side by side.

    python examples/compare_global.py results/verification/evaluation.csv /tmp/new.csv

Both CSVs come from ``examples/calibrate_verification.py collect`` on the same set and
seed (same knees, poses and images); rows are paired by knee, pose, image, views and
case. Prints, per setting and image kind, the pairs within 5 mm mTRE and the median
mTRE of each file (normal cases only: the made-to-fail rows have no true pose).
"""

from __future__ import annotations

import argparse
import csv

import numpy as np


def rows(path: str) -> dict[tuple, dict]:
    with open(path, newline="") as fh:
        return {(r["knee"], r["pose"], r["image"], r["views"], r["case"], r["setting"]): r
                for r in csv.DictReader(fh) if r["case"] == "normal" and r["setting"].startswith("global")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    a = ap.parse_args()
    before, after = rows(a.before), rows(a.after)
    keys = sorted(set(before) & set(after))
    print(f"{len(keys)} paired global rows")
    print("| setting | image | knees | n | within 5 mm before | after | median mTRE before (mm) | after |")
    print("|---|---|---|---|---|---|---|---|")
    for setting in ("global-1", "global-2"):
        for image in ("drr", "radiograph"):
            for group in ("llp26", "procedural"):
                ks = [k for k in keys if k[5] == setting and k[2] == image and k[0].startswith(group)]
                if not ks:
                    continue
                mb = np.array([float(before[k]["mtre"]) for k in ks])
                ma = np.array([float(after[k]["mtre"]) for k in ks])
                print(f"| {setting} | {image} | {group} | {len(ks)} | {int((mb < 5).sum())} | {int((ma < 5).sum())} | {np.median(mb):.1f} | {np.median(ma):.1f} |")


if __name__ == "__main__":
    main()
