"""What the side check (``Registrar(check_side=True)``) would decide, from collected rows.

    python examples/side_check_margins.py [--csv results/verification/calibration.csv results/verification/evaluation.csv ...] [--md results/verification/side_check.md]

``examples/calibrate_verification.py collect`` registers each knee's last pose twice with
the same images: to the knee's CT (``case=normal``) and to the CT mirrored left-right
(``case=mirrored``, the other side's bone). That pair is exactly the side check's
comparison, so its refined similarities say how the check decides without running it:
per file and image kind, the right (< 5 mm) refined registrations whose CT beats its
mirror, and the smallest margin; and the mirrored CTs' registrations that would pass
(their mirror, the knee's own CT, fitting less well).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from kneereg.metrics import SUCCESS_MM

KEY = ("knee", "image", "views", "setting")


def pairs(path: str) -> list[tuple[dict, dict]]:
    """(normal, mirrored) refined rows on the same images: each knee's last pose."""
    rows = [r for r in csv.DictReader(open(path)) if r["setting"].startswith("refined")]
    last: dict[str, int] = {}
    for r in rows:
        if r["case"] == "normal":
            last[r["knee"]] = max(last.get(r["knee"], -1), int(r["pose"]))
    normal = {tuple(r[k] for k in KEY): r for r in rows if r["case"] == "normal" and int(r["pose"]) == last[r["knee"]]}
    return [(normal[key], r) for r in rows if r["case"] == "mirrored" and (key := tuple(r[k] for k in KEY)) in normal]


def _sim(r: dict) -> float:
    s = float(r["similarity"]) if r["similarity"] not in ("", "nan") else float("nan")
    return s if np.isfinite(s) else -1.0  # no refined pose: the least similarity, as check_side records it


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", nargs="+", default=["results/verification/calibration.csv", "results/verification/evaluation.csv",
                                                 "results/verification/calibration_femur_points32k_1000.csv",
                                                 "results/verification/evaluation_femur_points32k_1000.csv"])
    ap.add_argument("--md", default="results/verification/side_check.md")
    a = ap.parse_args()
    md = ["# The side check on collected rows (`examples/side_check_margins.py`)", "",
          "Each knee's last pose registered (refined) to its own CT and to the CT mirrored left-right, same images. "
          "A right registration passes the side check when its similarity beats the mirror's; a mirrored CT's registration "
          "passes only when it beats the knee's own CT.", "",
          "| rows | image | right registrations | own CT beats mirror | smallest margin | mirrored CTs that would pass |",
          "|---|---|---|---|---|---|"]
    for path in a.csv:
        pp = pairs(path)
        for image in sorted({n["image"] for n, _ in pp}):
            sub = [(n, m) for n, m in pp if n["image"] == image]
            right = [(n, m) for n, m in sub if float(n["mtre"]) < SUCCESS_MM]
            margins = np.array([_sim(n) - _sim(m) for n, m in right])
            passes = sum(_sim(m) > _sim(n) for n, m in sub)
            md.append(f"| {Path(path).name} | {image} | {len(right)} | {int((margins > 0).sum())} | "
                      f"{margins.min() if margins.size else float('nan'):.3f} | {passes} of {len(sub)} |")
    Path(a.md).parent.mkdir(parents=True, exist_ok=True)
    Path(a.md).write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
