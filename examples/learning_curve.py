"""Learning curves of the real-anatomy trainings: ``docs/learning_curves.png``.

    python examples/learning_curve.py [--runs training/femur+training/femur-refine+training/femur-points32k+training/femur-mixed+training/femur-unet+training/femur-posture training/patella training/tibia+training/tibia-refine+training/tibia-points+training/tibia-points32k+training/tibia-mixed+training/tibia-unet training/fibula training/knee+training/knee-refine] [--heldout results/models/heldout_accuracy.json]

A run given as ``A+B`` is a run B that continued from A's weights (a later stage): both
are drawn on one axis, B after A, with a line where B starts.

x: training hours of the run (wall clock of the model steps, from train.csv's
samples/s, on this project's shared 2-core CPU; the hours before a fine-tune started
from a shipped model are not counted). y: correspondence accuracy (< 3 px) -- the
run's own validation shapes (eval.csv: shape-model samples never trained on, clean
whole-knee renders) and, where measured by examples/heldout_accuracy.py, the held-out
LLP26 subjects (bone-only / realistic radiographs, at the CT's posture), with step 0 =
the shipped model.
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


def chained(spec: str) -> tuple[list[Path], np.ndarray, np.ndarray, list[tuple[int, float]], list[float]]:
    """A run, or runs joined by ``+`` where each continues the one before (a later stage
    started from its weights): their steps and hours laid end to end, the validation
    points (step, accuracy) on the joined axis, and the hours where later runs start."""
    parts = [Path(p) for p in spec.split("+")]
    steps_all, hours_all, evals = [], [], []
    s0, h0, starts = 0, 0.0, []
    for i, run in enumerate(parts):
        if i:
            starts.append(h0)
        steps, hours = hours_at_steps(run)
        if (run / "eval.csv").exists():
            evals += [(s0 + int(r["step"]), float(r["val_acc"])) for r in csv.DictReader(open(run / "eval.csv"))]
        steps_all.append(s0 + steps)
        hours_all.append(h0 + hours)
        s0, h0 = int(s0 + steps[-1]), float(h0 + hours[-1])
    return parts, np.concatenate(steps_all), np.concatenate(hours_all), evals, starts


def on_chain(model: str, parts: list[Path]) -> bool:
    """Whether a held-out row's model lies on this chain: a shipped model, or a checkpoint
    of one of its runs (not of a trial branched off it)."""
    if not model.startswith("training/"):
        return True
    return Path(*Path(model.split()[0]).parts[:2]) in parts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="+", default=["training/femur+training/femur-refine+training/femur-points32k+training/femur-mixed+training/femur-unet+training/femur-posture", "training/patella", "training/tibia+training/tibia-refine+training/tibia-points+training/tibia-points32k+training/tibia-mixed+training/tibia-unet", "training/fibula", "training/knee+training/knee-refine"])
    ap.add_argument("--heldout", default="results/models/heldout_accuracy.json")
    ap.add_argument("--out", default="docs/learning_curves.png")
    args = ap.parse_args()
    held = json.loads(Path(args.heldout).read_text()) if Path(args.heldout).exists() else []
    runs = [r for r in args.runs if all((Path(p) / "train.csv").exists() for p in r.split("+"))]
    cols = min(3, len(runs))
    rows_ = -(-len(runs) // cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(5.5 * cols, 4 * rows_), squeeze=False)
    for ax in axes.flat[len(runs):]:
        ax.axis("off")
    for ax, run in zip(axes.flat, runs):
        parts, steps, hours, evals, starts = chained(run)
        bone = json.loads((parts[0] / "config.json").read_text())["config"]["bone"]
        if evals:
            ax.plot(np.interp([e[0] for e in evals], steps, hours), [e[1] for e in evals], "o-", label="validation shapes (whole knee, clean)")
        for h in starts:  # where a later stage starts
            ax.axvline(h, color="0.7", lw=0.8)
        for cond, style in (("bone", "s--"), ("realistic", "^--")):
            pts = sorted((int(h.get("step", 0)), h["val_acc"]) for h in held if h.get("bone") == bone and h["condition"] == cond
                         and h["set"] == "llp26" and not h.get("flexion_deg") and on_chain(h["model"], parts))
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
