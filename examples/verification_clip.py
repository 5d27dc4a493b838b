"""What clipping the verification's standardised features (``kneereg.verify.Z_CLIP``)
changes on the shipped calibrations' own rows and their held-out evaluation rows.

    python examples/verification_clip.py [--md results/verification_clip.md]

For each shipped calibration (single-bone and knee), on the settings it scores: the rows'
largest |z| over weighted features (right and wrong poses apart), and the right / wrong
registrations at or above the threshold with the logit on unclipped features (as before)
and on clipped ones (as now). No registration is rerun: p is a function of the rows'
recorded features.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from kneereg.calibrate import read_rows
from kneereg.verify import CALIBRATION_DIR, FEATURES, Z_CLIP, Calibration

sys.path.insert(0, str(Path(__file__).parent))
from knee_registration import _placed_rows  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
V = ROOT / "results" / "verification"
SETS = {  # calibration file: (its rows, the held-out evaluation rows)
    "femur": (["calibration_femur_ofx_U_0.csv", "calibration_femur_ofx_U_1.csv"], ["evaluation_femur_ofx_U_0.csv", "evaluation_femur_ofx_U_1.csv"]),
    "tibia": (["calibration_tibia32k_0.csv", "calibration_tibia32k_1.csv"], ["evaluation_tibia32k_0.csv", "evaluation_tibia32k_1.csv"]),
    "patella": (["calibration_patella.csv"], ["evaluation_patella.csv"]),
    "fibula": (["calibration_fibula.csv"], ["evaluation_fibula.csv"]),
    "tibia-knee": (["knee/calibration_tibia32k.jsonl"], ["knee/cases.jsonl"]),
    "patella-knee": (["knee/calibration_patella.jsonl"], ["knee/cases.jsonl"]),
}


def _rows(names: list[str], bone: str) -> list[dict]:
    """Collected CSV rows, or a knee file's rows of ``bone`` registered beside the femur."""
    if names[0].endswith(".jsonl"):
        return [r for n in names for r in _placed_rows(str(ROOT / "results" / n), bone)]
    return read_rows([V / n for n in names])


def _num(v: object) -> float:
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--md", type=Path, default=ROOT / "results" / "verification_clip.md")
    a = ap.parse_args()
    lines = ["# Clipping the verification's standardised features (`examples/verification_clip.py`)", "",
             f"Each shipped calibration on its own rows and on its held-out evaluation rows, settings it scores only; z = (feature - mean) / scale "
             f"over the features it weighs; 'verified' = p at or above the threshold, the logit on unclipped z (before) and on z clipped to "
             f"+-{Z_CLIP:g} (now). mTRE < 5 mm is right.", "",
             "| calibration | rows | n | right | max abs z, right (95% / max) | max abs z, wrong | right / wrong verified, unclipped | clipped |",
             "|---|---|---|---|---|---|---|---|"]
    for name, (cal_rows, eval_rows) in SETS.items():
        cal = Calibration.load(CALIBRATION_DIR / f"{name}.json")
        scored = cal.meta.get("fitted_on") or cal.meta.get("vouches_for")
        bone = name.split("-")[0]
        for tag, names in (("calibration", cal_rows), ("evaluation", eval_rows)):
            rows = [r for r in _rows(names, bone) if r.get("has_pose") in (True, "True", "true", "1", "1.0") and (not scored or r["setting"] in scored)]
            x = np.array([[_num(r[f]) for f in FEATURES] for r in rows])
            ok = np.isfinite(x).all(1)
            x, mtre = x[ok], np.array([_num(r["mtre"]) for r in rows])[ok]
            z = (x - cal.mean) / cal.scale
            zmax = np.abs(z[:, np.abs(cal.coef) > 0]).max(1)
            right = mtre < 5.0
            raw = 1 / (1 + np.exp(-np.clip(z @ cal.coef + cal.intercept, -40, 40))) >= cal.threshold
            now = cal.p_success(x) >= cal.threshold
            q = lambda m: "-" if not m.any() else f"{np.percentile(zmax[m], 95):.1f} / {zmax[m].max():.1f}"  # noqa: E731
            lines.append(f"| {name} | {tag} | {len(mtre)} | {right.sum()} | {q(right)} | {'-' if right.all() else f'{zmax[~right].max():.1f}'} | "
                         f"{np.sum(raw & right)} / {np.sum(raw & ~right)} | {np.sum(now & right)} / {np.sum(now & ~right)} |")
    with open(a.md, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
