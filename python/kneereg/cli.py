"""The ``kneereg`` command line: render, synth, train, register, evaluate, demo."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from .defaults import DEFAULT_PIXEL_SPACING, DEFAULT_SDD, DEFAULT_SHAPE, DEFAULT_SOD

if TYPE_CHECKING:  # numpy and the geometry load when a command runs, not for --help
    import numpy as np

    from .geometry import Pose, Projector



def _finite_json(x: object) -> object:
    """``x`` with NaN/inf floats replaced by None (strict JSON for other tools)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_json(v) for v in x]
    return x

def add_projector_args(p: argparse.ArgumentParser) -> None:
    """Detector options shared by every command that images (DESIGN.md defaults)."""
    g = p.add_argument_group("projector (defaults: DESIGN.md; a DICOM radiograph's own tags when omitted)")
    g.add_argument("--sdd", type=float, default=None, help=f"source-to-detector distance, mm (default {DEFAULT_SDD})")
    g.add_argument("--pixel-spacing", type=float, nargs="+", default=None, metavar="MM", help=f"pixel spacing du [dv], mm (default {DEFAULT_PIXEL_SPACING[0]})")
    g.add_argument("--shape", type=int, nargs=2, default=None, metavar=("H", "W"), help=f"detector rows and columns (default {DEFAULT_SHAPE[0]} {DEFAULT_SHAPE[1]}; for register: the image's)")
    g.add_argument("--principal-point", type=float, nargs=2, default=None, metavar=("CU", "CV"), help="principal point, pixels (default the detector centre)")


def projector_given(a: argparse.Namespace) -> bool:
    return any(getattr(a, k) is not None for k in ("sdd", "pixel_spacing", "shape", "principal_point"))


def projector_from_args(a: argparse.Namespace, shape: tuple[int, int] | None = None) -> Projector:
    """The projector the options describe (``shape`` fills an omitted ``--shape``)."""
    from .geometry import Projector

    ps = a.pixel_spacing or list(DEFAULT_PIXEL_SPACING)
    ps = ps if len(ps) == 2 else ps * 2
    sh = tuple(a.shape) if a.shape else (shape or DEFAULT_SHAPE)
    return Projector(a.sdd or DEFAULT_SDD, tuple(ps), sh, None if a.principal_point is None else tuple(a.principal_point))


def read_pose_json(path: str | Path) -> np.ndarray:
    """The ``"matrix"`` 4x4 of a pose JSON file (CT world mm -> camera)."""
    import numpy as np

    from .geometry import Pose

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
    import numpy as np

    from .geometry import Pose

    base = Pose.canonical_view(azimuth_deg, 0.0)
    return Pose(base.R, np.array([0.0, 0.0, sod]) - base.R @ centre)


def _render_main(a: argparse.Namespace) -> int:
    import numpy as np

    from .drr import render_drr, render_drr_labels
    from .geometry import Pose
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
    p = sub.add_parser("render", help=_HELP["render"], description="Render a DRR of a CT (NIfTI file or DICOM directory).")
    p.add_argument("ct", help="CT: .nii/.nii.gz or a DICOM series directory (HU)")
    p.add_argument("--label-map", help="segmentation on the CT's grid")
    p.add_argument("--labels", type=lambda s: [int(x) for x in s.split(",")], help="comma-separated labels: one DRR per label (e.g. 1,2)")
    p.add_argument("--sum-labels", action="store_true", help="write one DRR of the listed labels together")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--view", choices=["ap", "lateral"], default="ap", help="canonical view centred on the volume (or the labels)")
    src.add_argument("--pose", help="pose JSON whose \"matrix\" maps CT world mm to the camera")
    p.add_argument("--sod", type=float, default=DEFAULT_SOD, help="source-to-object distance for --view, mm")
    p.add_argument("--method", choices=["siddon", "trilinear", "slices", "slabs"], default="siddon")
    p.add_argument("--step", type=float, default=None, help="trilinear / slices / slabs step, mm")
    p.add_argument("--bits", type=int, choices=[8, 16], default=8, help="PNG/TIFF bit depth")
    p.add_argument("--out", required=True, help="output: .png, .tif, .npy (line integrals) or .nii.gz")
    add_projector_args(p)
    p.set_defaults(func=_render_main)


def _parse_label_values(items: list[str] | None) -> dict[str, int] | None:
    if not items:
        return None
    out: dict[str, int] = {}
    for it in items:
        name, _, val = it.partition("=")
        if not val.strip().lstrip("-").isdigit():
            raise ValueError(f"--label {it!r}: expected name=value, e.g. femur=12")
        out[name.strip().lower()] = int(val)
    from .data.bone import BONES

    return {**BONES, **out}


def _display_gamma(text: str) -> float | str | None:
    """``--display-gamma``: "auto", "none" or an exponent (validated by the Registrar)."""
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"--display-gamma: expected auto, none or an exponent > 0, got {text!r}") from None


def _registrar_options(a: argparse.Namespace) -> dict:
    """The :class:`~kneereg.register.Registrar` options ``kneereg register``'s flags set."""
    return dict(
        n_points=a.points, matching=a.matching, threshold_px=a.threshold, cache_dir=a.cache_dir, refine_volume=a.refine_volume,
        min_similarity=a.min_similarity, hypotheses=a.hypotheses, **({} if a.spin_deg is None else {"spin_deg": a.spin_deg}),
        display_gamma=_display_gamma(a.display_gamma), other_bones=None if a.other_bones == "none" else a.other_bones,
        finish=a.finish or None, **({} if a.merge_mm is None else {"merge_mm": a.merge_mm or None}), view_hypotheses=not a.no_view_hypotheses, min_p=a.min_p, check_side=a.check_side,
        refine_options={**({} if a.similarity is None else {"similarity": a.similarity}), **({} if a.psf_px is None else {"psf_px": a.psf_px})} or None,
    )


def _register_knee(a: argparse.Namespace, ct: object, rads: list, view_poses: list[np.ndarray]) -> int:
    """``kneereg register --bone all``: every bone, the joint angles, one JSON (docs/knee.md)."""
    import csv

    from .anatomy import read_landmarks
    from .geometry import Pose
    from .io.atomic import atomic_path
    from .data.bone import BONES
    from .knee import CSV_FIELDS, KneeOptions, KneeRegistrar, csv_row, knee_document

    if a.init or a.model:
        raise ValueError("--bone all: --init and --model apply to one bone; register that bone on its own")
    knee = KneeRegistrar(options=KneeOptions(joint_pass=not a.no_joint_pass), refine=a.refine, **_registrar_options(a))
    landmarks = read_landmarks(a.landmarks) if a.landmarks else None
    out = knee.register(ct, [r.image for r in rads], [r.projector for r in rads], view_poses, label_values=_parse_label_values(a.label) or None,
                        landmarks=landmarks, side=a.side, progress=lambda line: print(line, file=sys.stderr, flush=True))
    doc = {**knee_document(out, ct, knee._registrars), "radiographs": [str(x) for x in a.xray], "projectors": [r.projector.to_dict() for r in rads]}
    with atomic_path(a.out) as tmp:
        tmp.write_text(json.dumps(_finite_json(doc), indent=2, allow_nan=False))
    verdicts = ", ".join(f"{b} {'ok' if r.success else 'NOT verified'}" for b, r in out.bones.items())
    print(f"knee registered ({out.side}): {verdicts}; wrote {a.out}")
    if a.csv:
        path = Path(a.csv)
        new = not path.exists() or path.stat().st_size == 0
        with path.open("a", newline="") as f:  # one row per registration: a sequence of frames becomes a table
            w = csv.DictWriter(f, fieldnames=list(CSV_FIELDS))
            if new:
                w.writeheader()
            w.writerow(csv_row(out, [str(x) for x in a.xray]))
        print(f"appended a row to {a.csv}")
    if a.overlay:
        import cv2

        from .drr import render_drr
        from .viz import knee_overlay

        masks, verified = {}, {}
        pr = rads[0].projector
        for b, r in out.bones.items():
            if r.world_to_camera is None:
                continue
            vol = ct.volume(label=(_parse_label_values(a.label) or BONES)[b])
            masks[b] = render_drr(vol, Pose.from_matrix(r.world_to_camera @ ct.bone_to_world), pr) > 0
            verified[b] = r.success
        lines = [f"{j}: " + ("n/a" if v is None else f"flex {v.flexion_deg:.1f} valg {v.valgus_deg:.1f} ext {v.external_rotation_deg:.1f} deg") for j, v in out.joints.items()]
        rgb = knee_overlay(rads[0].image, masks, verified, lines)
        with atomic_path(a.overlay) as tmp:
            cv2.imwrite(str(tmp), rgb[..., ::-1])
        print(f"wrote {a.overlay}")
    return 0


def _register_main(a: argparse.Namespace) -> int:
    from .geometry import Pose
    from .io.atomic import atomic_path
    from .io.ct import load_ct
    from .register import Registrar, default_model_path
    from .track import is_frame_list, is_sequence

    sequence = is_sequence(a.xray)
    if not is_frame_list(a.xray) and len(a.view_pose or []) != len(a.xray) - 1:
        raise ValueError(f"--view-pose: expected {len(a.xray) - 1} file(s) for {len(a.xray)} radiographs, got {len(a.view_pose or [])}")
    if sequence and (a.bone == "all" or a.overlay):
        raise ValueError("a sequence of frames (a glob pattern or a frame list in --xray) registers one bone, without --overlay")
    ct = load_ct(a.ct, a.labels)
    view_poses = [read_pose_json(v) for v in (a.view_pose or [])]
    if sequence:
        return _register_sequence(a, ct, view_poses)
    rads = _read_radiographs(a, a.xray)
    images, projectors = [r.image for r in rads], [r.projector for r in rads]
    if a.bone == "all":
        return _register_knee(a, ct, rads, view_poses)
    reg = Registrar(a.model or default_model_path(a.bone), refine=a.refine, **_registrar_options(a))
    prepared = reg.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, a.bone, label_values=_parse_label_values(a.label))
    if a.init:
        # the user's world -> camera start, in the prepared bone frame
        init = Pose.from_matrix(read_pose_json(a.init) @ ct.bone_to_world @ prepared.bone.bone_to_ct())
        out = reg.refine_from(images, projectors, prepared, init, view_poses)
    else:
        out = reg.register(images, projectors, prepared, view_poses=view_poses, progress=lambda line: print(line, file=sys.stderr, flush=True))
    doc = _pose_document(a, reg, ct, out, a.xray, rads)
    with atomic_path(a.out) as tmp:
        tmp.write_text(json.dumps(_finite_json(doc), indent=2, allow_nan=False))
    p_txt = "" if out.p_success is None else f" (p_success {out.p_success:.2f})"
    print(f"{'registered' if out.success else 'FAILED'}: {out.reason}{p_txt}; wrote {a.out}")
    if out.pose is not None and a.overlay:
        import cv2

        from .drr import render_drr
        from .viz import silhouette_overlay, write_verdict

        mask = render_drr(prepared.bone.volume, out.pose, rads[0].projector) > 0
        rgb = write_verdict(silhouette_overlay(rads[0].image, mask), out.success, out.p_success)
        with atomic_path(a.overlay) as tmp:
            cv2.imwrite(str(tmp), rgb[..., ::-1])
        print(f"wrote {a.overlay}")
    # a failed verification is a normal, reported outcome; bad input exits 2 (main)
    return 0


def _read_radiographs(a: argparse.Namespace, paths: list[str]) -> list:
    """The radiographs at ``paths`` with their projectors (given options win; else a
    DICOM's tags, else DESIGN.md defaults at the image's shape)."""
    from .io.xray import read_radiograph

    return [read_radiograph(p, (lambda shape: projector_from_args(a, shape)) if projector_given(a) else None) for p in paths]


def _pose_document(a: argparse.Namespace, reg, ct, out, xray: list[str], rads: list) -> dict:
    """The pose.json of one single-bone registration (docs/conventions.md)."""
    import numpy as np

    from .geometry import Pose

    doc: dict = {
        "success": out.success,
        "reason": out.reason,
        "p_success": out.p_success,
        "min_p": reg.calibration.threshold if a.min_p is None and reg.calibration is not None else a.min_p,
        "verification": out.verification,
        "bone": a.bone,
        "frame": "CT world (mm, NIfTI/DICOM affine as nibabel reports it) -> camera of the first radiograph; Xc = R Xw + t",
        "ct": str(a.ct),
        "labels": str(a.labels),
        "radiographs": [str(x) for x in xray],
        "projectors": [r.projector.to_dict() for r in rads],
        "model_id": reg.model_id,
        "timings_ms": out.timings_ms,
        "inliers": [int(np.sum(i)) for i in out.inliers],
        "matches": [int(len(m["uv"])) for m in out.matches],
        "refinement": out.refinement,
        # each hypothesis' pose in the file's frame, like "matrix"
        "hypotheses": None if out.hypotheses is None else [
            {**{k: v for k, v in h.items() if k != "pose_ct"}, "matrix": None if h["pose_ct"] is None else (np.asarray(h["pose_ct"]) @ np.linalg.inv(ct.bone_to_world)).tolist()}
            for h in out.hypotheses
        ],
    }
    if out.pose_ct is not None:
        world = out.pose_world(ct.bone_to_world)
        wp = Pose.from_matrix(world)
        calibrated = out.std_calibrated
        # a pose that failed verification is kept for inspection under another name, so
        # that no pipeline reading "matrix" takes it for a registration
        doc.update({
            "matrix" if out.success else "unverified_matrix": world.tolist(),
            "euler_zxy_deg": wp.euler_zxy(degrees=True).tolist(),
            "rotation_vector_rad": wp.rotvec.tolist(),
            "covariance": None if out.covariance is None else np.asarray(out.covariance).tolist(),
            "covariance_order": "rotation vector (rad, camera frame) then translation (mm, camera frame) of the bone centroid",
            "covariance_source": "the global PnP solve's inlier scatter (local, not an error bound; see docs/registration.md)",
            "std_rotation_deg": None if out.std_rotation_deg is None else np.asarray(out.std_rotation_deg).tolist(),
            "std_translation_mm": None if out.std_translation_mm is None else np.asarray(out.std_translation_mm).tolist(),
            "std_source": out.std_source + ("; 95% interval = +-1.96 std, checked on held-out knees (results/reliability.md)" if calibrated else ""),
        })
    return doc


def _register_sequence(a: argparse.Namespace, ct: object, view_poses: list[np.ndarray]) -> int:
    """A sequence of frames of one CT (kneereg.track): the CT prepared once, each frame
    tracked from the last verified pose, init-free when that fails; ``--out`` is a
    directory: one pose JSON per frame and ``poses.csv`` (rewritten after every frame)."""
    from .io.atomic import atomic_path
    from .register import Registrar, default_model_path
    from .track import TrackOptions, csv_row, read_sequence, track, write_csv

    if a.init:
        raise ValueError("--init: not with a sequence (the first frame is registered init-free)")
    views = len(view_poses) + 1  # a frame list gives every view per line; patterns one per view
    frames = read_sequence(a.xray if len(a.xray) > 1 else a.xray[0], views=views)
    out_dir = Path(a.out)
    if out_dir.suffix.lower() == ".json":
        raise ValueError(f"--out {a.out}: with a sequence, --out is a directory (a pose JSON per frame and poses.csv)")
    out_dir.mkdir(parents=True, exist_ok=True)
    reg = Registrar(a.model or default_model_path(a.bone), refine=True, **_registrar_options(a))
    prepared = reg.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, a.bone, label_values=_parse_label_values(a.label))  # type: ignore[attr-defined]
    current: list = []  # the frame being registered (read one at a time: a long sequence stays off the memory)

    def stream():
        for f in frames:
            current[:] = _read_radiographs(a, f)
            yield [r.image for r in current], [r.projector for r in current]

    rows = []
    opts = TrackOptions(retry_every=a.retry_every, first_level=a.track_first_level, others_every=a.track_others_every, predict=not a.no_track_predict,
                        **({} if a.track_hold_tissue is None else {"hold_tissue": a.track_hold_tissue}),
                        **({"refine_options": {}} if a.track_jacobian == "central" else {}))
    for i, (mode, out, ms) in enumerate(track(reg, prepared, stream(), view_poses, opts)):
        doc = {**_pose_document(a, reg, ct, out, frames[i], current), "frame": i, "mode": mode}
        name = out_dir / f"frame_{i:05d}.json"
        with atomic_path(name) as tmp:
            tmp.write_text(json.dumps(_finite_json(doc), indent=2, allow_nan=False))
        world = out.pose_world(ct.bone_to_world) if out.success else None  # type: ignore[attr-defined]
        rows.append(csv_row(i, frames[i], mode, out, world, ms))
        write_csv(out_dir / "poses.csv", rows)
        print(f"frame {i + 1}/{len(frames)} {mode}: {'registered' if out.success else 'FAILED'} ({out.reason}) {ms / 1e3:.1f} s", flush=True)
    ok = sum(r["success"] is True for r in rows)
    print(f"{ok} of {len(rows)} frames verified; wrote {out_dir / 'poses.csv'} and a pose JSON per frame")
    return 0


def _angles_main(a: argparse.Namespace) -> int:
    """``kneereg angles``: the joint-angle figure of a ``--bone all --csv`` session."""
    import cv2

    from .io.atomic import atomic_path
    from .knee import read_angles_csv
    from .viz import joint_angle_figure

    if not str(a.out).lower().endswith(".png"):
        raise ValueError(f"--out {a.out}: expected a .png path")
    angles = read_angles_csv(a.csv)
    rgb = joint_angle_figure(angles)
    with atomic_path(a.out) as tmp:
        if not cv2.imwrite(str(tmp), rgb[..., ::-1]):
            raise ValueError(f"--out {a.out}: could not write the PNG")
    n = max(len(v) for s in angles.values() for v in s.values())
    print(f"wrote {a.out} ({', '.join(angles)} over {n} frame(s))")
    return 0


def _add_angles(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("angles", help=_HELP["angles"], description="Plot the joint angles of a `kneereg register --bone all --csv` session over its rows (frames).")
    p.add_argument("csv", help="the session CSV (one row per knee registration)")
    p.add_argument("--out", required=True, help="figure .png")
    p.set_defaults(func=_angles_main)


def _add_register(sub: argparse._SubParsersAction) -> None:
    from .similarity import SIMILARITIES

    p = sub.add_parser("register", help=_HELP["register"])
    p.add_argument("--ct", required=True, help="CT: .nii/.nii.gz or DICOM series directory (HU)")
    p.add_argument("--labels", required=True, help="segmentation on the CT's grid")
    p.add_argument("--bone", default="femur", help="femur | tibia | patella, or all: every bone the label map holds, with the joint angles (docs/knee.md) (default femur)")
    p.add_argument("--landmarks", help="with --bone all: landmarks JSON (world mm) for the anatomical frames (default: frames from the bone geometry)")
    p.add_argument("--side", choices=["left", "right"], default=None, help="with --bone all: which knee (default: from the landmarks or the fibula's side)")
    p.add_argument("--csv", help="with --bone all: append one row (verdicts, joint angles) to this CSV")
    p.add_argument("--no-joint-pass", action="store_true", help="with --bone all: skip the last refinement of each bone with the others at their registered poses")
    p.add_argument("--label", action="append", metavar="NAME=VALUE", help="map a bone to your label value, e.g. --label femur=12")
    p.add_argument("--xray", action="append", required=True, help="radiograph: .png/.tif (8/16 bit), .npy (line integrals) or DICOM DX/CR; repeat for a second view. A glob pattern ('frames/*.png', quoted) or a frame list (.txt/.csv, one frame per line) registers a sequence (kneereg.track): --out is then a directory")
    p.add_argument("--view-pose", action="append", help="JSON 4x4 from the first view's camera to the next view's camera")
    p.add_argument("--model", help="checkpoint (default: the shipped model for --bone)")
    p.add_argument("--points", type=int, default=4096, help="CT points matched against (default %(default)s)")
    p.add_argument("--matching", choices=["top1", "mutual"], default="top1")
    p.add_argument("--threshold", type=float, default=3.0, help="RANSAC inlier threshold, px")
    p.add_argument("--cache-dir", default=None, help="cache CT features here (keyed by content hash)")
    p.add_argument("--refine", action="store_true", help="polish the pose by intensity refinement (kept only if it improves)")
    p.add_argument("--hypotheses", type=int, default=3, help="with --refine: refine up to this many global poses and keep the most similar (default %(default)s)")
    p.add_argument("--min-similarity", type=float, default=None, help="with --refine: report success=false when the best image similarity stays below this (verification)")
    p.add_argument("--spin-deg", type=float, nargs="*", default=None, metavar="DEG", help="with --refine: also refine the best global pose turned by these angles about the bone's long axis (default: kneereg.register.SPIN_DEFAULTS; no angles: off)")
    p.add_argument("--refine-volume", default="tissue", choices=["tissue", "contrast", "attenuation"], help="with --refine: what the DRRs show -- the bone over the CT's soft tissue (radiographs), the bone's contrast, or its attenuation (bone-only DRRs) (default %(default)s)")
    p.add_argument("--similarity", default=None, choices=list(SIMILARITIES), help="with --refine: image similarity (default: the registrar's, local gradient NCC)")
    p.add_argument("--psf-px", type=float, default=None, help="with --refine: the detector's blur (Gaussian sigma, pixels; measure it once with an edge phantom), modelled in the DRRs (default: none)")
    p.add_argument("--display-gamma", default="auto", metavar="auto|none|GAMMA", help="with --refine: the radiograph's display map (image ~ attenuation ** GAMMA), undone before a second refinement pass; auto estimates it (radiographs only) (default %(default)s)")
    p.add_argument("--other-bones", default="refine", choices=["refine", "posture", "none"], help="with --refine on radiographs: the CT's other bones in the DRRs -- each placed by its own refinement from the CT's posture (default), moving with this bone at the CT's posture (a rigid knee), or left out")
    p.add_argument("--finish", type=int, default=0, metavar="N", help="with --refine: screen every hypothesis on the coarse pyramid levels and finish only the best consensus and the N-1 most similar others at full resolution (~35%% faster, a little less precise); 0 finishes all (default %(default)s)")
    p.add_argument("--merge-mm", type=float, default=None, metavar="MM", help="with --refine: screen every hypothesis on the coarse levels and finish one of each group within MM (mean point distance); 0 finishes every hypothesis; default: as the bone's shipped calibration was fitted")
    p.add_argument("--no-view-hypotheses", action="store_true", help="with --refine and two views: do not let each view's own global solve compete with the joint one")
    p.add_argument("--min-p", type=float, default=None, metavar="P", help="success=true only when the calibrated p_success (probability that the pose is within 5 mm) is >= P (default: the calibration's precision-first threshold)")
    p.add_argument("--check-side", action=argparse.BooleanOptionalAction, default=None,
                   help="with --refine: also register the CT mirrored left-right and refuse the pose (success=false) where the mirror fits the radiograph as well -- "
                        "a CT of the other knee; about twice the time (default: on where the bone's calibration was fitted with it, off elsewhere)")
    p.add_argument("--init", help="start pose JSON (world -> camera): skip the global solve, refine from it (implies --refine)")
    p.add_argument("--track-first-level", type=int, default=1, metavar="L", help="a sequence: tracked frames refine from this pyramid level on (0: all levels; default %(default)s)")
    p.add_argument("--no-track-predict", action="store_true", help="a sequence: start each tracked frame from the last pose, not from the constant-velocity prediction of the last two verified frames")
    p.add_argument("--track-jacobian", choices=["analytic", "central"], default="analytic",
                   help="a sequence: how tracked frames are refined: analytic (default, TRACK_REFINE_OPTIONS: the DRR's derivative in one pass, one damped step per iteration) or central (twelve probe renders and three damped steps, as an init-free registration)")
    p.add_argument("--track-hold-tissue", action=argparse.BooleanOptionalAction, default=None,
                   help="a sequence: tracked frames hold the soft tissue where the frame starts while the bone is refined (TrackOptions.hold_tissue, on by default; off: it moves with the bone, about twice the time)")
    p.add_argument("--track-others-every", type=int, default=1, metavar="N", help="a sequence: tracked frames place the other bones on every N-th frame, carrying them with this bone in between (default %(default)s)")
    p.add_argument("--retry-every", type=int, default=10, metavar="N", help="a sequence: of the frames in a row whose tracked pose does not verify, search init-free on every N-th only (default %(default)s; 1: each, a search of a minute or two per refused frame)")
    p.add_argument("--out", required=True, help="pose JSON (a sequence: a directory)")
    p.add_argument("--overlay", help="PNG of the projected bone silhouette over the first radiograph")
    add_projector_args(p)
    p.set_defaults(func=_register_main)


# Every command: (name, module, function adding its full sub-parser, one-line help).
# Only the command being run is imported and built, so ``kneereg --help`` and light
# commands (render) do not pay for torch; the one-line help here is what the top-level
# listing shows (tests/test_cli_start.py checks it equals each full parser's).
COMMANDS: tuple[tuple[str, str, str, str], ...] = (
    ("render", "kneereg.cli", "_add_render", "render a DRR of a CT (standalone renderer)"),
    ("register", "kneereg.cli", "_add_register", "register a CT bone to one or two radiographs (no initial pose)"),
    ("synth", "kneereg.phantom.cli", "add_synth_parser", "write a procedural knee cohort (ct.nii.gz, labels.nii.gz, landmarks.json per patient)"),
    ("train", "kneereg.train", "add_train_parser", "train a correspondence model (one bone or the whole knee)"),
    ("evaluate", "kneereg.evaluate", "add_evaluate_parser", "the paper's evaluation protocol on held-out procedural patients"),
    ("demo", "kneereg.evaluate", "add_demo_parser", "the main job: register held-out procedural knees with the shipped models"),
    ("segment", "kneereg.segment", "add_segment_parser", "label a radiograph's bone pixels with the CT's label values, through the models (no 2-D labels)"),
    ("finetune", "kneereg.finetune", "add_finetune_parser", "adapt a model to your X-ray system: train its 2-D encoder on your registered films"),
    ("landmarks", "kneereg.landmarks", "add_landmarks_parser", "locate anatomical landmarks on a CT from the models' 3-D embedding (no clicking)"),
    ("angles", "kneereg.cli", "_add_angles", "plot the joint angles of a register --bone all --csv session over its frames"),
)
_HELP = {name: text for name, _, _, text in COMMANDS}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``kneereg`` parser with ``command``'s options in full (every command's when
    None) and a one-line entry for each of the others."""
    import importlib

    parser = argparse.ArgumentParser(prog="kneereg", description="Init-free 2D/3D registration of knee bones.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, module, fn, text in COMMANDS:
        if command is None or name == command:
            getattr(importlib.import_module(module), fn)(sub)
        else:
            sub.add_parser(name, help=text)
    return parser


def _import_nibabel_lean() -> None:
    """Import nibabel with pydicom kept out of it. nibabel's NIfTI module imports pydicom
    (slow: it pulls in requests and PIL) only to parse DICOM header extensions of NIfTI
    files, which kneereg never reads (they stay raw bytes). pydicom itself stays
    importable, so a DICOM series is still read with it. Done for the CLI's own process
    only; importing the kneereg library leaves nibabel's imports alone."""
    if "nibabel" in sys.modules or "pydicom" in sys.modules:
        return
    sys.modules["pydicom"] = None  # type: ignore[assignment]  # importing it now raises ImportError: nibabel treats it as absent
    try:
        import nibabel  # noqa: F401
    finally:
        del sys.modules["pydicom"]


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    first = next((x for x in argv if not x.startswith("-")), None)
    known = {name for name, *_ in COMMANDS}
    parser = build_parser(first if first in known else "")
    args = parser.parse_args(argv)
    _import_nibabel_lean()
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"kneereg {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
