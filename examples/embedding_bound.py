"""Which encoder limits a model's correspondence accuracy: the 2-D or the 3-D side?

    python examples/embedding_bound.py --models python/kneereg/assets/models/femur.pt
    python examples/embedding_bound.py --models ... --knees 6 --condition realistic --json results/models/embedding_bound.json

For held-out LLP26 views (as ``examples/heldout_accuracy.py``) it reports, per model:

* ``model``: the model's accuracy (< 3 px, the training metric, every pixel with a
  positive sampled point);
* ``oracle``: the same with each pixel's feature replaced by the normalised mean of its
  positives' 3-D features -- a pixel feature the 2-D encoder could in principle
  produce. Its accuracy is what the 3-D embedding allows; the gap to ``model`` is the
  2-D encoder's;
* the share within 5 and 10 px and the median error (px), which separate imprecise
  matches (near the truth) from wrong ones (another part of the bone).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch.nn import functional as F

from heldout_accuracy import append_json, knees, patients, view_batches  # type: ignore[import-not-found]
from kneereg.models.model import CorrespondenceModel


def view_errors(g: torch.Tensor, f: torch.Tensor, uv: torch.Tensor, indptr: torch.Tensor, indices: torch.Tensor, row0: int, col0: int) -> dict[str, np.ndarray]:
    """Per-pixel match errors (px) of one view, for the model's and the oracle's pixel
    features: ``g`` ``(d, H, W)``, ``f`` ``(N, d)``, ``uv`` ``(N, 2)``; the view's CSR rows
    start at ``row0`` and its point columns at ``col0``."""
    d, h, w = g.shape
    rows = torch.arange(row0, row0 + h * w)
    start, stop = indptr[rows], indptr[rows + 1]
    pix = (stop > start).nonzero().flatten()  # (M,) pixels with a positive
    counts = (stop - start)[pix]
    cols = torch.cat([indices[start[p]:stop[p]] for p in pix.tolist()]) - col0  # positives, pixel by pixel
    owner = torch.repeat_interleave(torch.arange(len(pix)), counts)
    oracle = F.normalize(torch.zeros(len(pix), d).index_add_(0, owner, f[cols]), dim=-1)  # (M, d)
    puv = torch.stack([pix % w, pix // w], -1).to(uv.dtype)  # (M, 2)
    out = {}
    for name, feats in (("model", g.flatten(1)[:, pix].T), ("oracle", oracle)):
        best = (feats @ f.T).argmax(-1)
        out[name] = (uv[best] - puv).norm(dim=-1).numpy()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--knees", type=int, default=3, help="the first K held-out LLP26 knees")
    ap.add_argument("--views", type=int, default=4, help="views per knee")
    ap.add_argument("--points", type=int, default=4096, help="sampled bone points per view (the registrar's default)")
    ap.add_argument("--condition", choices=["full", "realistic"], default="realistic")
    ap.add_argument("--json", default=None, help="append the rows to this JSON list")
    args = ap.parse_args()
    torch.set_num_threads(1)
    raw = list(knees("llp26"))[: args.knees]
    rows = []
    for path in args.models:
        model = CorrespondenceModel.load(path).eval()
        errs: dict[str, list[np.ndarray]] = {"model": [], "oracle": []}
        with torch.no_grad():
            for batch in view_batches(patients(model, raw), args.condition, args.views, args.points):
                g, _, f = model(batch["volume"], batch["points"], batch["volume_index"], batch["drr"])
                hw, n = g.shape[2] * g.shape[3], f.shape[1]
                for i in range(g.shape[0]):
                    for k, e in view_errors(g[i], f[i], batch["uv"][i], batch["indptr"], batch["indices"], i * hw, i * n).items():
                        errs[k].append(e)
        for k, v in errs.items():
            e = np.concatenate(v)
            row = {"model": path, "features": k, "condition": args.condition, "knees": args.knees, "views": args.views, "points": args.points,
                   "acc_3px": float(np.mean(e <= 3)), "acc_5px": float(np.mean(e <= 5)), "acc_10px": float(np.mean(e <= 10)),
                   "median_px": float(np.median(e)), "pixels": int(len(e))}
            rows.append(row)
            print(f"{path:48s} {k:7s} <3px {row['acc_3px']:.3f}  <5px {row['acc_5px']:.3f}  <10px {row['acc_10px']:.3f}  median {row['median_px']:.2f} px", flush=True)
    append_json(args.json, rows)


if __name__ == "__main__":
    main()
