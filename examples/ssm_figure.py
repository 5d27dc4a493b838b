"""Real training knees beside knees sampled for training: ``docs/llp26_ssm_samples.png``.

    python examples/ssm_figure.py [--subjects 0 7 17] [--samples 3] [--seed 12]

Left columns: LLP26 training subjects as they are; right columns: new knees drawn by
:mod:`kneereg.phantom.llp26_ssm` (a shape model of the 20 training subjects only,
mode weights within +-3 SD, a smooth B-spline warp and size/aspect scaling), each
checked to be closed, self-consistent bones. Siddon DRRs of the full CT, AP and
lateral. Needs ``pip install 'kneereg[llp26]'`` (MPL-2.0 bone shapes).
"""

from __future__ import annotations

import argparse

from kneereg.phantom.cohort import patient_seed
from kneereg.phantom.llp26 import make_llp26_knee
from kneereg.phantom.llp26_ssm import sample_training_shape
from kneereg.viz import save_knee_views


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, nargs="+", default=[0, 7, 17])
    ap.add_argument("--samples", type=int, default=3)
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--out", default="docs/llp26_ssm_samples.png")
    args = ap.parse_args()
    knees = []
    for s in args.subjects:
        k = make_llp26_knee(s, spacing=1.5, seed=patient_seed(args.seed, s))
        knees.append((k, f"real: subject {s}\n{k.params.side}, flex {k.params.flexion:.0f}°"))
    for i in range(args.samples):
        seed = patient_seed(args.seed, 100 + i)
        shape, info = sample_training_shape(seed)
        k = make_llp26_knee(shape, spacing=1.5, seed=seed, side=("left", "right")[i % 2])
        sc = info["scale"]
        knees.append((k, f"sampled #{i} (x{sc[0]:.2f}/{sc[1]:.2f}/{sc[2]:.2f})\n{k.params.side}, flex {k.params.flexion:.0f}°, {len(info['rejected'])} rejected"))
    save_knee_views(args.out, knees, "LLP26 training subjects (left) and knees sampled from their shape model + warps (right): DRRs, AP / lateral")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
