"""Training-data throughput: samples/s of the DRR stream and where the time goes.

Runs the default data configuration of ``kneereg.train.TrainConfig`` (phantom
femurs at 1 mm, 128 x 128 DRRs, bone-only Siddon rendering, 2048 points,
augmentation on)
on a few cached patients and reports

* the stage breakdown in one process (rendering / labels (projection + CSR) /
  augmentation / Python: pose sampling, point draws, tensor packing), and
* end-to-end samples/s through a ``DataLoader`` with 0, 1 and 2 workers
  (collate included), to compare with the issue's target of >= 200 samples/s.

Usage: ``python benchmarks/data.py [--patients 3] [--batches 12] [key=value ...]``
(``key=value`` overrides ``TrainConfig.data`` fields, e.g. ``render=full``).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from kneereg.data.dataset import DrrDataset, make_loader, prepare_patients
from kneereg.train import TrainConfig, apply_overrides, from_dict


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--patients", type=int, default=3)
    ap.add_argument("--batches", type=int, default=60, help="batches of batch_size per measurement")
    ap.add_argument("--bone", default="femur")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    base = TrainConfig(bone=args.bone).to_dict()
    cfg = from_dict(TrainConfig, apply_overrides(base, [f"data.{o}" for o in args.overrides]))
    d, m = cfg.data, cfg.model
    ids = [str(d.first_seed + i) for i in range(args.patients)]
    t = time.perf_counter()
    dirs = prepare_patients(d, ids, cfg.bone, m.grid_size, m.grid_spacing)
    print(f"patients ready in {time.perf_counter() - t:.1f} s (cached in {d.cache_dir})")

    # 1. stage breakdown, in this process
    ds = DrrDataset(dirs, d, cfg.batch_size, seed=0)
    ds.timings = {}
    ds.batch_samples(0)  # warm-up (opens the memory maps)
    ds.timings = {}
    t = time.perf_counter()
    for b in range(1, args.batches + 1):
        ds.batch_samples(b)
    wall = time.perf_counter() - t
    tm = ds.timings
    n = tm.pop("samples")
    share = {k: v / wall for k, v in tm.items()}
    print(f"\nin-process: {n / wall:.1f} samples/s ({1e3 * wall / n:.2f} ms/sample)")
    for k, v in share.items():
        print(f"  {k:8s} {100 * v:5.1f} %  ({1e3 * tm[k] / n:.2f} ms/sample)")

    # 2. end to end through the DataLoader
    rates = {}
    for workers in (0, 1, 2):
        loader = make_loader(DrrDataset(dirs, d, cfg.batch_size, seed=1, num_batches=args.batches + 1), workers)
        it = iter(loader)
        next(it)  # worker start-up; later batches may already be prefetched, so
        t = time.perf_counter()  # measure over many batches (--batches) to dilute that
        count = sum(batch["drr"].shape[0] for batch in it)
        rates[workers] = count / (time.perf_counter() - t)
        print(f"DataLoader num_workers={workers}: {rates[workers]:.1f} samples/s")
    print(json.dumps({
        "config": {"bone": cfg.bone, "render": d.render, "method": d.method, "image": d.image_size, "n_points": d.n_points,
                   "views_per_volume": d.views_per_volume, "batch_size": cfg.batch_size, "cpus": os.cpu_count(),
                   "torch_threads": torch.get_num_threads()},
        "in_process_samples_per_s": round(n / wall, 1),
        "share": {k: round(v, 3) for k, v in share.items()},
        "loader_samples_per_s": {str(k): round(v, 1) for k, v in rates.items()},
        "target_samples_per_s": 200,
    }))


if __name__ == "__main__":
    main()
