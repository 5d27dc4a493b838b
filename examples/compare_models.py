"""Registrations of two models on the same verification rows, side by side.

    python examples/compare_models.py results/verification/evaluation.csv /tmp/new.csv [--stage refined]

Both CSVs come from ``examples/calibrate_verification.py collect`` on the same set and
seed (same knees, poses and images); rows are paired by knee, pose, image, views and
case. Prints, per setting (``--stage``: the global solves, the refined registrations, or
both) and image kind, the pairs within 5 mm mTRE, the median mTRE and the median time
of each file (normal cases only: the made-to-fail rows have no true pose).
"""

from __future__ import annotations

import argparse
import csv

import numpy as np


SETTINGS = {"global": ("global-1", "global-2"), "refined": ("refined-1", "refined-2"),
            "all": ("global-1", "global-2", "refined-1", "refined-2")}


def rows(path: str, settings: tuple[str, ...]) -> dict[tuple, dict]:
    """The normal-case rows of one CSV in ``settings``, keyed by what pairs them."""
    with open(path, newline="") as fh:
        return {(r["knee"], r["pose"], r["image"], r["views"], r["case"], r["setting"]): r
                for r in csv.DictReader(fh) if r["case"] == "normal" and r["setting"] in settings}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--stage", choices=sorted(SETTINGS), default="global")
    a = ap.parse_args()
    settings = SETTINGS[a.stage]
    before, after = rows(a.before, settings), rows(a.after, settings)
    keys = sorted(set(before) & set(after))
    print(f"{len(keys)} paired rows ({a.stage})")
    print("| setting | image | knees | n | within 5 mm before | after | median mTRE before (mm) | after | median s before | after |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for setting in settings:
        for image in ("drr", "radiograph"):
            for group in ("llp26", "procedural"):
                ks = [k for k in keys if k[5] == setting and k[2] == image and k[0].startswith(group)]
                if not ks:
                    continue
                mb = np.array([float(before[k]["mtre"]) for k in ks])
                ma = np.array([float(after[k]["mtre"]) for k in ks])
                tb = np.median([float(before[k]["time_ms"]) / 1e3 for k in ks])
                ta = np.median([float(after[k]["time_ms"]) / 1e3 for k in ks])
                print(f"| {setting} | {image} | {group} | {len(ks)} | {int((mb < 5).sum())} | {int((ma < 5).sum())} | "
                      f"{np.median(mb):.1f} | {np.median(ma):.1f} | {tb:.1f} | {ta:.1f} |")


if __name__ == "__main__":
    main()
