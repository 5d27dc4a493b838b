"""Landmarks in the frozen 3-D embedding (issue 20, item 3; paper section 4.4).

    python examples/landmark_study.py [--bones femur tibia patella] [--atlas-out python/kneereg/assets/landmarks]

Knees: the 26 LLP26 subjects (``make_llp26_knee(s, seed=s)``, 1 mm), each on its own
side and mirrored. (a) The paper's study: nearest-centroid identity of each landmark's
embedding vector, leave one *subject* out (both sides of the subject left out), on the
native side, over all 26 subjects and over the 6 held-out ones (never trained on);
region accuracy collapses medial/lateral (``kneereg.landmarks.REGIONS``). (b) The user
feature: an atlas from the 20 training subjects (both sides) -- the shipped one -- locates
the landmarks on the 6 held-out subjects (both sides); the error is the distance to the
generator's landmark. Writes ``results/landmarks.md``, ``docs/landmark_confusion.png`` and
the atlases. The localisation weighs the embedding against the atlas's prior position (its mean in
the bone's anatomical frame); the weight is chosen by leave-one-subject-out on the
training knees, and the prior alone (weight 0) is reported beside.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from kneereg.landmarks import LANDMARK_BONES, REGIONS, build_atlas, decode_lopo, landmark_features, landmark_offsets, locate
from kneereg.models.model import CorrespondenceModel
from kneereg.register import default_model_path, embedding_id

CACHE = Path("results/landmarks/knees")
WEIGHTS = (0.0, 5.0, 10.0, 20.0, 50.0, 100.0)  # the embedding's weight against the prior, chosen by LOO on training knees


def knee(subject: int, mirrored: bool):
    """(hu int16, labels, spacing, origin, landmarks) of one LLP26 knee, cached on disk."""
    from kneereg.phantom.llp26 import make_llp26_knee

    path = CACHE / f"{subject}_{'m' if mirrored else 'n'}.npz"
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            lm = json.loads(str(z["landmarks"]))
            return z["hu"].astype(np.float32), z["labels"], tuple(z["spacing"]), z["origin"], {k: np.asarray(v) for k, v in lm.items()}
    k = make_llp26_knee(subject, spacing=1.0, seed=subject, side=None)
    if mirrored:
        k = make_llp26_knee(subject, spacing=1.0, seed=subject, side="left" if k.params.side == "right" else "right")
    path.parent.mkdir(parents=True, exist_ok=True)
    lm = {n: np.asarray(v, float).tolist() for n, v in k.landmarks.items()}
    np.savez_compressed(path, hu=np.round(k.hu).astype(np.int16), labels=k.labels, spacing=np.asarray(k.spacing), origin=np.asarray(k.origin), landmarks=json.dumps(lm))
    return k.hu, k.labels, tuple(k.spacing), np.asarray(k.origin), {n: np.asarray(v) for n, v in lm.items()}


def main() -> None:
    from kneereg.phantom.llp26 import LLP26_HELD_OUT, LLP26_TRAIN

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bones", nargs="+", default=["femur", "tibia", "patella"])
    ap.add_argument("--atlas-out", default="python/kneereg/assets/landmarks")
    ap.add_argument("--md", default="results/landmarks.md")
    ap.add_argument("--png", default="docs/landmark_confusion.png")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    subjects = sorted([*LLP26_TRAIN, *LLP26_HELD_OUT])
    md = ["# Landmarks from the frozen 3-D embedding (`examples/landmark_study.py`)", "",
          "LLP26 subjects, 1 mm, each on its own side and mirrored; models as shipped.", ""]
    figs = []
    for bone in a.bones:
        try:
            path = default_model_path(bone)
        except FileNotFoundError:
            md += [f"## {bone}: no model ships; skipped", ""]
            continue
        model = CorrespondenceModel.load(path).eval()
        feats: dict[tuple[int, bool], dict[str, np.ndarray]] = {}
        truth: dict[tuple[int, bool], dict[str, np.ndarray]] = {}
        offs: dict[tuple[int, bool], dict[str, np.ndarray]] = {}
        for s in subjects:
            for m in (False, True):
                hu, lab, sp, org, lm = knee(s, m)
                mine = {n: v for n, v in lm.items() if LANDMARK_BONES.get(n) == bone}
                if not mine:
                    continue
                feats[(s, m)] = landmark_features(model, hu, lab, sp, org, mine)
                offs[(s, m)] = landmark_offsets(lab, sp, org, mine, bone)
                truth[(s, m)] = mine
        if not feats:
            continue
        names = sorted({n for f in feats.values() for n in f}, key=list(LANDMARK_BONES).index)
        md += [f"## {bone} ({len(names)} landmarks: {', '.join(names)})", ""]
        if len(names) > 1:
            # (a) LOPO over subjects, native side; the subject's mirrored knee is left out too
            native = [feats[(s, False)] for s in subjects]
            order, conf = decode_lopo(native)
            held = [i for i, s in enumerate(subjects) if s in LLP26_HELD_OUT]
            _, conf_held = decode_lopo(native, held)
            for label, c in (("all 26 subjects", conf), ("6 held-out subjects", conf_held)):
                ident = np.trace(c) / c.sum()
                reg_ok = sum(c[i, j] for i in range(len(order)) for j in range(len(order)) if REGIONS[order[i]] == REGIONS[order[j]]) / c.sum()
                md.append(f"- LOPO nearest centroid, {label}: identity **{ident:.1%}**, region **{reg_ok:.1%}** ({c.sum()} landmark vectors)")
            figs.append((bone, order, conf))
        # (b) atlas from the training subjects (both sides), located on the held-out ones;
        # the embedding's weight against the prior chosen by leave-one-subject-out on the training knees
        train = [key for key in feats if key[0] in LLP26_TRAIN]

        def atlas_without(subject: int | None):
            keep = [k for k in train if k[0] != subject]
            return build_atlas(model, embedding_id(model), [feats[k] for k in keep], [offs[k] for k in keep])

        def errors(keys, atlas_of, weight) -> list[float]:
            out = []
            for s_, m_ in keys:
                hu, lab, sp, org, _ = knee(s_, m_)
                got = locate(model, atlas_of(s_), hu, lab, sp, org, weight=weight)
                out += [float(np.linalg.norm(np.asarray(r["xyz"]) - truth[(s_, m_)][n])) for n, r in got.items()]
            return out

        loo = {w: float(np.median(errors(train, atlas_without, w))) for w in WEIGHTS}
        best_w = min(loo, key=lambda w: (loo[w], w))
        atlas = atlas_without(None)
        atlas.similarity_weight = best_w
        Path(a.atlas_out).mkdir(parents=True, exist_ok=True)
        atlas.save(Path(a.atlas_out) / f"{bone}.json")
        held = [(s_, m_) for s_ in LLP26_HELD_OUT for m_ in (False, True)]
        errs: dict[str, list[float]] = {n: [] for n in atlas.names}
        confs: dict[str, list[float]] = {n: [] for n in atlas.names}
        prior: dict[str, list[float]] = {n: [] for n in atlas.names}
        for s_, m_ in held:
            hu, lab, sp, org, _ = knee(s_, m_)
            for n, r in locate(model, atlas, hu, lab, sp, org).items():
                errs[n].append(float(np.linalg.norm(np.asarray(r["xyz"]) - truth[(s_, m_)][n])))
                confs[n].append(float(r["confidence"]))
                prior[n].append(float(np.linalg.norm(np.asarray(r["prior_xyz"]) - truth[(s_, m_)][n])))
        allerr = [e for v in errs.values() for e in v]
        held_by_w = {w: float(np.median(errors(held, lambda _s: atlas, w))) for w in WEIGHTS}
        md += ["", f"`kneereg landmarks` (atlas: {atlas.patients} training knees; 12 held-out knees): median error **{np.median(allerr):.1f} mm** "
               f"(target 4 mm), 90th percentile {np.percentile(allerr, 90):.1f} mm, with the embedding's weight {best_w:g} chosen by "
               "leave-one-subject-out on the training knees (0 = the atlas's prior position alone).", "",
               "| embedding weight | " + " | ".join(f"{w:g}" for w in WEIGHTS) + " |", "|---|" + "---|" * len(WEIGHTS),
               "| training knees, leave one subject out: median mm | " + " | ".join(f"{loo[w]:.1f}" for w in WEIGHTS) + " |",
               "| held-out knees: median mm (for reference; not used to choose) | " + " | ".join(f"{held_by_w[w]:.1f}" for w in WEIGHTS) + " |", "",
               "| landmark | median mm | max mm | prior alone: median mm | median confidence |", "|---|---|---|---|---|"]
        md += [f"| {n} | {np.median(errs[n]):.1f} | {np.max(errs[n]):.1f} | {np.median(prior[n]):.1f} | {np.median(confs[n]):.2f} |" for n in atlas.names]
        md.append("")
        print("\n".join(md[-len(atlas.names) - 6:]), flush=True)
    if figs:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(figs), figsize=(5.5 * len(figs), 4.8), squeeze=False)
        for ax, (bone, order, conf) in zip(axes[0], figs):
            rows = conf / np.maximum(conf.sum(1, keepdims=True), 1)
            ax.imshow(rows, cmap="viridis", vmin=0, vmax=1)
            short = [n.replace("_condyle", "").replace("_epicondyle", " epic.").replace("medial_", "M ").replace("lateral_", "L ").replace("_", " ") for n in order]
            ax.set_xticks(range(len(order)), short, rotation=60, ha="right", fontsize=8)
            ax.set_yticks(range(len(order)), short, fontsize=8)
            for i in range(len(order)):
                for j in range(len(order)):
                    if conf[i, j]:
                        ax.text(j, i, str(conf[i, j]), ha="center", va="center", color="w" if rows[i, j] < 0.6 else "k", fontsize=8)
            ax.set_title(f"{bone}: LOPO nearest centroid (26 subjects)")
            ax.set_xlabel("decoded")
            ax.set_ylabel("truth")
        fig.tight_layout()
        fig.savefig(a.png, dpi=110)
    Path(a.md).write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
