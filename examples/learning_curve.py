"""Learning curves of the real-anatomy trainings: ``docs/learning_curves.png``.

    python examples/learning_curve.py [--runs training/femur training/patella training/tibia training/fibula training/knee] [--heldout results/models/heldout_accuracy.json]

x: training hours of the run (wall clock of the model steps, from train.csv's
samples/s, on this project's shared 2-core CPU; the hours before a fine-tune started
from a shipped model are not counted). y: correspondence accuracy (< 3 px) -- the
run's own validation shapes (eval.csv: shape-model samples never trained on, clean
whole-knee renders) and, where measured by examples/heldout_accuracy.py, the held-out
LLP26 subjects (bone-only / realistic radiographs), with step 0 = the shipped model.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def hours_at_steps(run: Path) -> tuple[np.ndarray, np.ndarray]:
    cfg = json.loads((run / "config.json").read_text())["config"]
    rows = list(csv.DictReader(open(run / "train.csv")))
    steps = np.array([int(r["step"]) for r in rows])
    per = np.diff(np.concatenate([[0], steps])) * cfg["batch_size"] / np.array([float(r["samples_per_s"]) for r in rows])
    return steps, np.cumsum(per) / 3600.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="+", default=["training/femur", "training/patella", "training/tibia", "training/fibula", "training/knee"])
    ap.add_argument("--heldout", default="results/models/heldout_accuracy.json")
    ap.add_argument("--out", default="docs/learning_curves.png")
    args = ap.parse_args()
    held = json.loads(Path(args.heldout).read_text()) if Path(args.heldout).exists() else []
    runs = [Path(r) for r in args.runs if (Path(r) / "train.csv").exists()]
    cols = min(3, len(runs))
    rows_ = -(-len(runs) // cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(5.5 * cols, 4 * rows_), squeeze=False)
    for ax in axes.flat[len(runs):]:
        ax.axis("off")
    for ax, run in zip(axes.flat, runs):
        steps, hours = hours_at_steps(run)
        bone = json.loads((run / "config.json").read_text())["config"]["bone"]
        if (run / "eval.csv").exists():
            ev = list(csv.DictReader(open(run / "eval.csv")))
            es = np.array([int(r["step"]) for r in ev])
            ax.plot(np.interp(es, steps, hours), [float(r["val_acc"]) for r in ev], "o-", label="validation shapes (whole knee, clean)")
        for cond, style in (("bone", "s--"), ("realistic", "^--")):
            pts = sorted((int(h.get("step", 0)), h["val_acc"]) for h in held if h.get("bone") == bone and h["condition"] == cond and h["set"] == "llp26")
            if pts:
                s = np.array([p[0] for p in pts])
                ax.plot(np.interp(s, steps, hours, left=0.0), [p[1] for p in pts], style, label=f"held-out LLP26, {'bone-only' if cond == 'bone' else 'realistic'}")
        ax.set(title=f"{bone}: fine-tune on real shapes" + (" (no bone label)" if bone == "knee" else ""), xlabel="training hours (shared 2-core CPU)", ylabel="corr. accuracy (< 3 px)", ylim=(0, 1))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
