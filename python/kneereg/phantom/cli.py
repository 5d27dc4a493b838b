"""``kneereg synth``: write a procedural knee cohort.

Wire into the main CLI with::

    from .phantom.cli import add_synth_parser
    add_synth_parser(subparsers)   # sets func=synth_main

    kneereg synth --patients 200 --out cohort/ [--seed S] [--spacing 1.0] [--no-soft-tissue]
    kneereg synth --source llp26 --out llp26/   # 26 real-anatomy knees (needs kneereg[llp26], MPL-2.0)
    kneereg synth --source llp26-train --patients 40 --out real/   # 20 training subjects x 2 sides, warped
    kneereg synth --source llp26-ssm --patients 40 --seed 1 --out ssm/   # new shapes, training-only shape model
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from .cohort import SOURCES


def add_synth_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``synth`` sub-command to an ``argparse`` sub-parsers object."""
    p = subparsers.add_parser(
        "synth",
        help="write a procedural knee cohort (ct.nii.gz, labels.nii.gz, landmarks.json per patient)",
        description="Generate procedural knee CTs with femur/tibia/fibula/patella labels and landmarks.",
    )
    p.add_argument(
        "--source",
        choices=SOURCES,
        default="procedural",
        help="procedural phantoms; the 26 real LLP26 bone shapes (optional package musculoskeletal-models, MPL-2.0); "
        "llp26-train: the 20 training subjects, both sides, warped and scaled; llp26-ssm: new shapes from a shape "
        "model of the training subjects only",
    )
    p.add_argument("--warp-mm", type=float, default=2.5, help="llp26-train/-ssm: SD of the smooth B-spline warp, mm (0: none; default 2.5)")
    p.add_argument(
        "--scale-range", type=float, nargs=2, default=(0.88, 1.12), metavar=("LO", "HI"), help="llp26-train/-ssm: overall size factor range (default 0.88 1.12)"
    )
    p.add_argument(
        "--patients", type=int, default=None, help="number of patients (> 0; required for procedural, llp26 default 26 = one per subject)"
    )
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="cohort seed (default 0)")
    p.add_argument("--spacing", type=float, default=1.0, help="voxel size in mm (default 1.0)")
    p.add_argument("--no-soft-tissue", action="store_true", help="bones in air: no muscle, fat or skin")
    p.add_argument("--held-out", type=float, default=0.2, help="share of patients held out (default 0.2; procedural only, llp26 splits by subject)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=synth_main)
    return p


def synth_main(args: argparse.Namespace) -> int:
    """Run ``synth`` from parsed arguments; returns the exit code."""
    from .cohort import write_cohort
    from .llp26_ssm import ShapeVariation

    if args.source in ("procedural", "llp26-train", "llp26-ssm") and args.patients is None:
        print(f"kneereg synth: --patients is required for --source {args.source}", file=sys.stderr)
        return 2
    try:
        variation = ShapeVariation(warp_mm=args.warp_mm, scale_range=tuple(args.scale_range))
    except ValueError as e:
        print(f"kneereg synth: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    meta = write_cohort(
        args.out,
        n_patients=args.patients,
        seed=args.seed,
        spacing=args.spacing,
        soft_tissue=not args.no_soft_tissue,
        progress=not args.quiet,
        held_out=args.held_out,
        source=args.source,
        variation=variation,
    )
    dt = time.perf_counter() - t0
    n_train, n_held = len(meta["split"]["train"]), len(meta["split"]["held_out"])
    print(
        f"wrote {meta['n_patients']} patients to {args.out} ({n_train} train, {n_held} held out) "
        f"in {dt:.0f} s ({dt / meta['n_patients']:.1f} s/patient)",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry: ``python -m kneereg.phantom.cli --patients 4 --out cohort/``."""
    parser = argparse.ArgumentParser(prog="kneereg")
    sub = parser.add_subparsers(dest="command", required=True)
    add_synth_parser(sub)
    args = parser.parse_args(["synth", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
