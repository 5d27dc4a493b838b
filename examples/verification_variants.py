"""Leave-one-knee-out counts of verification variants on collected calibration rows.

    python examples/verification_variants.py --csv results/verification/calibration.csv
    python examples/verification_variants.py --csv results/verification/calibration_femur_mixed_{0,1}.csv --variants base beyond10 l2=0.1

For each variant, the refined registrations accepted (right, wrong) when each calibration
knee is scored by a calibration fitted without it (``kneereg.calibrate.out_of_fold``),
fitted on all rows and on the refined rows only -- the numbers ``fit --fit-on auto``
chooses between. Variants only re-read what the rows hold (no registration is rerun):

* ``base``: the shipped features and fit;
* ``beyondD``: a runner-up hypothesis counts only if more than D mm from the pose (two
  poses closer than twice the 5 mm criterion can both be right); rows whose recorded
  runner-up is nearer get "no runner-up" (an upper bound on what a recollection gives);
* ``ambT``: ``hypothesis_gap`` and ``runner_up_mm`` replaced by one ambiguity,
  ``log1p(runner_up_mm * exp(-gap / T))``;
* ``gapxsim``: adds ``hypothesis_gap * similarity``, so the gap can count where the
  similarity is low (a mirrored or another patient's CT) and not where it is high;
* ``l2=X``: the logistic model's L2 weight (1 when shipped).

Only calibration knees are read: variants are compared here before any held-out row is.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from kneereg.calibrate import REFINED, out_of_fold, read_rows
from kneereg.verify import FEATURES


def variant(rows: list[dict[str, Any]], name: str) -> tuple[list[dict[str, Any]], tuple[str, ...], float]:
    """(rows, features, l2) of a variant named as in the module docstring."""
    rows = [dict(r) for r in rows]
    if name == "base":
        return rows, FEATURES, 1.0
    if name.startswith("l2="):
        return rows, FEATURES, float(name[3:])
    if name.startswith("beyond"):
        d = float(name[len("beyond"):])
        for r in rows:
            if r["has_pose"] and float(r["runner_up_mm"]) <= d:
                r["hypothesis_gap"], r["runner_up_mm"] = 0.2, 0.0
        return rows, FEATURES, 1.0
    if name.startswith("amb"):
        tau = float(name[3:])
        for r in rows:
            if r["has_pose"]:
                r["ambiguity"] = float(np.log1p(float(r["runner_up_mm"]) * np.exp(-max(float(r["hypothesis_gap"]), 0.0) / tau)))
        feats = tuple(f for f in FEATURES if f not in ("hypothesis_gap", "runner_up_mm")) + ("ambiguity",)
        return rows, feats, 1.0
    if name == "gapxsim":
        for r in rows:
            if r["has_pose"]:
                r["gap_x_similarity"] = float(r["hypothesis_gap"]) * float(r["similarity"])
        return rows, FEATURES + ("gap_x_similarity",), 1.0
    raise ValueError(f"variant {name!r}: expected base, beyondD, ambT, gapxsim or l2=X (module docstring)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", nargs="+", required=True, help="calibration rows (examples/calibrate_verification.py collect)")
    ap.add_argument("--variants", nargs="+", default=["base", "beyond10", "amb0.05", "l2=0.1", "l2=10"])
    a = ap.parse_args()
    rows = read_rows(a.csv)
    print("| variant | fitted on all rows: right, wrong | fitted on refined rows: right, wrong |\n|---|---|---|")
    for name in a.variants:
        vrows, feats, l2 = variant(rows, name)
        counts = [out_of_fold(vrows, on, l2=l2, features=feats) for on in (None, REFINED)]
        print(f"| {name} | {counts[0][0]}, {counts[0][1]} | {counts[1][0]}, {counts[1][1]} |", flush=True)


if __name__ == "__main__":
    main()
