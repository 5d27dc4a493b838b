"""The ``kneereg`` command line: render, synth, train, register, evaluate, demo."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from .geometry import DEFAULT_PIXEL_SPACING, DEFAULT_SDD, DEFAULT_SHAPE, DEFAULT_SOD, Pose, Projector


def add_projector_args(p: argparse.ArgumentParser) -> None:
    """Detector options shared by every command that images (DESIGN.md defaults)."""
    g = p.add_argument_group("projector")
    g.add_argument("--sdd", type=float, default=DEFAULT_SDD, help="source-to-detector distance, mm (default %(default)s)")
    g.add_argument("--pixel-spacing", type=float, nargs="+", default=list(DEFAULT_PIXEL_SPACING), metavar="MM", help="pixel spacing du [dv], mm (default 1.6)")
    g.add_argument("--shape", type=int, nargs=2, default=list(DEFAULT_SHAPE), metavar=("H", "W"), help="detector rows and columns (default 128 128)")
    g.add_argument("--principal-point", type=float, nargs=2, default=None, metavar=("CU", "CV"), help="principal point, pixels (default the detector centre)")


def projector_from_args(a: argparse.Namespace) -> Projector:
    ps = a.pixel_spacing if len(a.pixel_spacing) == 2 else a.pixel_spacing * 2
    return Projector(a.sdd, tuple(ps), tuple(a.shape), None if a.principal_point is None else tuple(a.principal_point))


def read_pose_json(path: str | Path) -> np.ndarray:
    """The ``"matrix"`` 4x4 of a pose JSON file (CT world mm -> camera)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
        m = np.asarray(doc["matrix"] if isinstance(doc, dict) else doc, dtype=np.float64)
    except FileNotFoundError:
        raise
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{p}: expected JSON with a 4x4 \"matrix\" ({type(e).__name__}: {e})") from None
    Pose.from_matrix(m)  # validates
    return m


def view_pose(azimuth_deg: float, centre: np.ndarray, sod: float) -> Pose:
    """Canonical view at ``azimuth_deg`` with bone-frame point ``centre`` at depth ``sod``."""
    base = Pose.canonical_view(azimuth_deg, 0.0)
    return Pose(base.R, np.array([0.0, 0.0, sod]) - base.R @ centre)


def _render_main(a: argparse.Namespace) -> int:
    from .drr import render_drr, render_drr_labels
    from .io.ct import load_ct
    from .io.images import write_image

    ct = load_ct(a.ct, a.label_map)
    proj = projector_from_args(a)
    vol = ct.volume()
    if a.pose:
        pose = Pose.from_matrix(read_pose_json(a.pose) @ ct.bone_to_world)
    else:
        centre = vol.centre
        if a.labels and ct.labels is not None:
            centre = np.argwhere(np.isin(ct.labels, a.labels)).mean(0) * vol.spacing + vol.origin
        pose = view_pose({"ap": 0.0, "lateral": 90.0}[a.view], centre, a.sod)
    if a.labels:
        if ct.labels is None:
            raise SystemExit("error: --labels needs --label-map")
        imgs = render_drr_labels(vol, ct.labels, a.labels, pose, proj)
        if a.sum_labels:
            imgs = imgs.sum(0, keepdims=True)
    else:
        imgs = render_drr(vol, pose, proj, method=a.method, step=a.step)[None]
    out = Path(a.out)
    if len(imgs) == 1:
        write_image(out, imgs[0], proj.pixel_spacing, bits=a.bits)
        print(f"wrote {out}")
    else:
        stem = out.name[: -len(".nii.gz")] if out.name.endswith(".nii.gz") else out.stem
        suffix = out.name[len(stem) :]
        for lab, img in zip(a.labels, imgs):
            path = out.with_name(f"{stem}_label{lab}{suffix}")
            write_image(path, img, proj.pixel_spacing, bits=a.bits)
            print(f"wrote {path}")
    return 0


def _add_render(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render a DRR of a CT (standalone renderer)", description="Render a DRR of a CT (NIfTI file or DICOM directory).")
    p.add_argument("ct", help="CT: .nii/.nii.gz or a DICOM series directory (HU)")
    p.add_argument("--label-map", help="segmentation on the CT's grid")
    p.add_argument("--labels", type=lambda s: [int(x) for x in s.split(",")], help="comma-separated labels: one DRR per label (e.g. 1,2)")
    p.add_argument("--sum-labels", action="store_true", help="write one DRR of the listed labels together")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--view", choices=["ap", "lateral"], default="ap", help="canonical view centred on the volume (or the labels)")
    src.add_argument("--pose", help="pose JSON whose \"matrix\" maps CT world mm to the camera")
    p.add_argument("--sod", type=float, default=DEFAULT_SOD, help="source-to-object distance for --view, mm")
    p.add_argument("--method", choices=["siddon", "trilinear"], default="siddon")
    p.add_argument("--step", type=float, default=None, help="trilinear step, mm")
    p.add_argument("--bits", type=int, choices=[8, 16], default=8, help="PNG/TIFF bit depth")
    p.add_argument("--out", required=True, help="output: .png, .tif, .npy (line integrals) or .nii.gz")
    add_projector_args(p)
    p.set_defaults(func=_render_main)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kneereg", description="Init-free 2D/3D registration of knee bones.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_render(sub)
    for module, fn in _SUBCOMMANDS:
        try:
            mod = __import__(f"kneereg.{module}", fromlist=[fn])
        except ImportError as e:  # a subcommand whose optional parts are absent
            if "kneereg" in str(e):
                raise
            continue
        getattr(mod, fn)(sub)
    return parser


# (module, function adding the subparser): each command lives beside its code.
_SUBCOMMANDS: list[tuple[str, str]] = []


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"kneereg {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
