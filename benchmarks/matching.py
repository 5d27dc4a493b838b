"""Feature matching: kneereg's fused Rust kernel vs torch matmul + argmax, one process.

Registration's matching step: P confident pixels x N CT points, d-dimensional
embeddings, each pixel's best point (``top1``) and optionally each point's best
pixel (``mutual``). The peer is what the registrar did before: ``(F @ G.T).argmax``
in torch (MKL/oneDNN matmul, then a pass over the P x N matrix).

    python benchmarks/matching.py [--pixels 3000] [--points 4096] [--dim 16] [--repeats 30]

Prints the median wall time per call and the ratio for 1 thread and for all
threads (torch.set_num_threads and a rayon pool of the same size).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import numpy as np


def run(threads: int, p: int, n: int, d: int, repeats: int) -> None:
    import torch

    from kneereg import _core

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(p, d)).astype(np.float32)
    b = rng.normal(size=(n, d)).astype(np.float32)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)

    def torch_top1() -> object:
        return (ta @ tb.T).argmax(1)

    def torch_mutual() -> object:
        s = ta @ tb.T
        return s.argmax(1), s.argmax(0)

    cases = {
        "top1": (lambda: _core.match_features(a, b, False), torch_top1),
        "mutual": (lambda: _core.match_features(a, b, True), torch_mutual),
    }
    for name, (ours, peer) in cases.items():
        t_ours, t_peer = [], []
        ours(), peer()  # warm-up
        for _ in range(repeats):  # interleaved, so load changes hit both alike
            t0 = time.perf_counter()
            ours()
            t1 = time.perf_counter()
            peer()
            t2 = time.perf_counter()
            t_ours.append(t1 - t0)
            t_peer.append(t2 - t1)
        mo, mp = statistics.median(t_ours) * 1e3, statistics.median(t_peer) * 1e3
        gmac = p * n * d / (mo * 1e-3) / 1e9
        print(f"{threads} thread(s) {name:6s} P={p} N={n} d={d}: kneereg {mo:7.2f} ms ({gmac:5.1f} GMAC/s)  torch {mp:7.2f} ms  ratio {mp / mo:5.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pixels", type=int, default=3000)
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--dim", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=0, help="internal: run one thread count in this process")
    args = ap.parse_args()
    if args.threads:
        run(args.threads, args.pixels, args.points, args.dim, args.repeats)
        return
    # rayon's pool size is fixed at first use, so each thread count gets its own process
    for threads in sorted({1, os.cpu_count() or 1}):
        env = {**os.environ, "RAYON_NUM_THREADS": str(threads)}
        subprocess.run([sys.executable, __file__, f"--threads={threads}", *sys.argv[1:]], env=env, check=True)


if __name__ == "__main__":
    main()
