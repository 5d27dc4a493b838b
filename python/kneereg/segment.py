"""The CT's segmentation carried onto a radiograph through the models (no 2-D labels).

kneereg ships one correspondence model per bone, each trained to find its bone's pixels
(the foreground head) and match them to that bone's CT points. A pixel gets the CT label
value of the bone whose model claims it most confidently (foreground probability above
``min_confidence``), 0 where none does (``--per-bone``). By default ONE whole-knee
model routes each foreground pixel through the label of its matched 3-D point instead
(paper 4.4, :mod:`kneereg.identity`): more accurate on held-out knees
(results/segment.md) and one network instead of four.
Single-bone pixels -- where exactly one bone's projected labels lie -- are what
:func:`single_bone_accuracy` scores (pixels where bones overlap have no one answer).
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

from .geometry import Pose, Projector
from .volume import Volume

__all__ = ["segment_radiograph", "segment_through_knee", "project_labels", "projected_labels", "single_bone_accuracy", "MIN_CONFIDENCE"]

MIN_CONFIDENCE = 0.5


def segment_radiograph(image: np.ndarray, projector: Projector, registrars: Mapping[str, object], prepared: Mapping[str, object],
                       label_values: Mapping[str, int], min_confidence: float = MIN_CONFIDENCE) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(H, W)`` uint8 label image (the CT's label values) and each bone's foreground
    probability map, from ``registrars[bone].match`` on the bone's prepared CT."""
    probs: dict[str, np.ndarray] = {}
    for bone, reg in registrars.items():
        probs[bone] = np.asarray(reg.match(image, projector, prepared[bone])["confidence"], np.float32)  # type: ignore[attr-defined]
    if not probs:
        raise ValueError("segment_radiograph: no bone models given")
    names = list(probs)
    stack = np.stack([probs[b] for b in names])
    best = stack.argmax(0)
    values = np.array([label_values[b] for b in names], np.uint8)
    out = np.where(stack.max(0) > min_confidence, values[best], 0).astype(np.uint8)
    return out, probs


def segment_through_knee(image: np.ndarray, projector: Projector, registrar: object, prepared: object,
                         min_confidence: float = MIN_CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """``(H, W)`` uint8 label image and the foreground probability map from ONE
    whole-knee model: each foreground pixel gets the label of its nearest CT point."""
    from .identity import match_every_pixel, point_labels, transfer_labels

    m = match_every_pixel(registrar, image, projector, prepared)  # type: ignore[arg-type]
    seg = transfer_labels(m, point_labels(prepared), projector.shape, min_confidence=min_confidence)  # type: ignore[arg-type]
    return seg, np.asarray(m["confidence"], np.float32)


def project_labels(parts: Iterable[tuple[int, Volume, Pose]], projector: Projector) -> tuple[np.ndarray, np.ndarray]:
    """``(labels uint8, count)`` of bones ``(label value, volume, pose)`` each projected on
    its own: ``count`` bones on each pixel's ray, ``labels`` the value where exactly one
    lies (0 where none does or bones overlap)."""
    from .drr import render_drr

    h, w = projector.shape
    count = np.zeros((h, w), np.int32)
    lab = np.zeros((h, w), np.uint8)
    for v, vol, pose in parts:
        m = render_drr(vol, pose, projector) > 0
        count += m
        lab[m] = v
    lab[count != 1] = 0
    return lab, count


def projected_labels(ct, world_to_camera: Mapping[str, np.ndarray], projector: Projector, label_values: Mapping[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """The truth (or a registered pose's) label image: each bone's labels projected at
    its pose; returns ``(labels uint8, count)`` with ``count`` the number of bones on each
    pixel's ray (0 where none; > 1 where bones overlap, labelled 0)."""
    return project_labels(((label_values[b], ct.volume(label=label_values[b]), Pose.from_matrix(np.asarray(pose) @ ct.bone_to_world))
                           for b, pose in world_to_camera.items()), projector)


def single_bone_accuracy(predicted: np.ndarray, truth: np.ndarray, count: np.ndarray) -> float:
    """Share of single-bone pixels (``count == 1``) whose predicted label is the truth's."""
    single = count == 1
    if not single.any():
        raise ValueError("no single-bone pixel in the image")
    return float((predicted[single] == truth[single]).mean())


def add_segment_parser(sub) -> None:
    """``kneereg segment``: the CT's labels transferred onto a radiograph."""
    from .cli import add_projector_args

    p = sub.add_parser("segment", help="label a radiograph's bone pixels with the CT's label values, through the models (no 2-D labels)")
    p.add_argument("--ct", required=True, help="CT: .nii/.nii.gz or DICOM series directory (HU)")
    p.add_argument("--labels", required=True, help="segmentation on the CT's grid")
    p.add_argument("--label", action="append", metavar="NAME=VALUE", help="map a bone to your label value, e.g. --label femur=12")
    p.add_argument("--xray", required=True, help="radiograph: .png/.tif, .npy or DICOM")
    p.add_argument("--out", required=True, help="uint8 PNG of the CT's label values (0 background)")
    p.add_argument("--overlay", help="colour PNG of the labels over the radiograph")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--model", help="a whole-knee model (bone: knee): every foreground pixel through its matched point's label (default: the shipped knee.pt)")
    g.add_argument("--per-bone", action="store_true", help="use one shipped model per bone instead (each pixel to the bone whose model claims it most confidently)")
    p.add_argument("--pose", help="a registration JSON (kneereg register; --bone all for every bone): also write <out>_projected.png and report the agreement")
    add_projector_args(p)
    p.set_defaults(func=_segment_main)


def _segment_main(a) -> int:
    import json
    from pathlib import Path

    import cv2

    from .cli import _parse_label_values, projector_from_args, projector_given
    from .data.bone import BONES
    from .io.atomic import atomic_path
    from .io.ct import load_ct
    from .io.xray import read_radiograph
    from .register import Registrar, default_model_path, shipped_models
    from .viz import BONE_COLOURS, _normalise

    ct = load_ct(a.ct, a.labels)
    values = _parse_label_values(a.label) or dict(BONES)
    rad = read_radiograph(a.xray, (lambda shape: projector_from_args(a, shape)) if projector_given(a) else None)
    model = a.model or (None if a.per_bone or "knee" not in shipped_models() else str(default_model_path("knee")))
    if model:
        knee = Registrar(model, verification=None, refine_volume="attenuation")
        if knee.bone_name != "knee":
            raise ValueError(f"--model {model}: a whole-knee model (bone 'knee') is expected, this one was trained for {knee.bone_name!r}")
        present = [b for b in values if b in BONES and np.any(ct.labels == values[b])]
        if not present:
            raise ValueError(f"{a.labels}: none of the bone labels {values} is in the label map")
        prepared = knee.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, "knee", label_values={b: values[b] for b in present})
        seg, _ = segment_through_knee(rad.image, rad.projector, knee, prepared)
    else:
        present = [b for b in values if b in BONES and np.any(ct.labels == values[b]) and b in shipped_models()]
        if not present:
            raise ValueError(f"{a.labels}: no bone with a shipped model in the label map (values {values})")
        regs = {b: Registrar(default_model_path(b), verification=None, refine_volume="attenuation") for b in present}
        prep = {b: r.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, b, label_values=values) for b, r in regs.items()}
        seg, _ = segment_radiograph(rad.image, rad.projector, regs, prep, values)

    def write(path: str, img: np.ndarray) -> None:
        with atomic_path(path, suffix=Path(path).suffix or ".png") as tmp:
            if not cv2.imwrite(str(tmp), img):
                raise ValueError(f"{path}: could not write the image (expected a .png path)")

    write(a.out, seg)
    print(f"wrote {a.out} ({', '.join(f'{b} {int((seg == values[b]).sum())} px' for b in present)})")
    if a.overlay:
        g = _normalise(rad.image)
        rgb = np.stack([g, g, g], -1)
        for b in present:
            m = seg == values[b]
            rgb[m] = 0.55 * rgb[m] + 0.45 * np.asarray(BONE_COLOURS.get(b, (1, 1, 1)))
        write(a.overlay, (rgb[..., ::-1] * 255).round().astype(np.uint8))
        print(f"wrote {a.overlay}")
    if a.pose:
        doc = json.loads(Path(a.pose).read_text())
        bones = doc.get("bones") or {doc.get("bone", "femur"): doc}
        poses = {b: np.asarray(e.get("matrix", e.get("unverified_matrix"))) for b, e in bones.items() if (e.get("matrix") or e.get("unverified_matrix")) is not None and b in values}
        truth, count = projected_labels(ct, poses, rad.projector, values)
        stem = Path(a.out)
        write(str(stem.with_name(stem.stem + "_projected" + stem.suffix)), truth)
        if (count == 1).any():
            print(f"agreement with the projected labels on single-bone pixels: {single_bone_accuracy(seg, truth, count):.1%}")
    return 0
