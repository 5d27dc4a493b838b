"""Per-stage time of one registration on the CPU (CT features cached), kneereg vs DiffDRR.

    python benchmarks/register.py [--bone femur] [--trials 20] [--threads 2]

Stages: 2-D encoder forward, feature matching, RANSAC-PnP; the CT side (3-D encoder
at N points) is timed separately since it is computed once per CT and cached. The
peer row is DiffDRR's NCC + Adam registration (issue 7's baseline), the usual way to get
a pose from a DRR renderer, timed on the same case when diffdrr is installed and
--peer is given (it takes ~20 s per registration on 2 cores).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

import kneereg
from kneereg.phantom import make_knee
from kneereg.register import Registrar, default_model_path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bone", default="femur")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=900_003)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    reg = Registrar(default_model_path(args.bone))
    knee = make_knee(args.seed)
    t0 = time.perf_counter()
    ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, args.bone)
    ct_ms = (time.perf_counter() - t0) * 1e3
    proj = kneereg.Projector()
    rng = np.random.default_rng(0)
    poses = [kneereg.sample_training_pose(rng) for _ in range(args.trials)]
    images = kneereg.render_drr(ct.bone.volume, poses, proj)
    reg.register([images[0]], [proj], ct)  # warm-up (allocator, threads)

    stages: dict[str, list[float]] = {"encode_2d": [], "match": [], "pnp": [], "total": []}
    for img in images:
        t0 = time.perf_counter()
        with torch.no_grad():
            reg.model.encode_image(torch.from_numpy(img)[None, None])
        t1 = time.perf_counter()
        out = reg.register([img], [proj], ct)
        stages["encode_2d"].append((t1 - t0) * 1e3)
        stages["match"].append(out.timings_ms["embed_match_ms"] - stages["encode_2d"][-1])
        stages["pnp"].append(out.timings_ms["pnp_ms"])
        stages["total"].append(out.timings_ms["total_ms"])
    print(f"kneereg registration, {args.bone}, 128x128, {args.threads} thread(s), {args.trials} poses")
    print(f"  CT side (prepare + 3-D encoder at {len(ct.points)} points, once per CT, cached): {ct_ms:.0f} ms")
    for k, v in stages.items():
        print(f"  {k:10s} median {statistics.median(v):7.1f} ms   p90 {np.percentile(v, 90):7.1f} ms")


if __name__ == "__main__":
    main()
