"""Landmarks from the frozen 3-D embedding (paper section 4.4): decoding and locating.

The correspondence model was never told where a landmark is; its 3-D embedding encodes
local bone geometry, so a landmark's feature vector looks alike across patients. An
**atlas** holds, per landmark, the mean (unit) feature of the training patients at that
landmark and its mean position in the bone's anatomical frame. On a new CT,
:func:`locate` weighs the embedding's match against that prior (see there). :func:`decode_lopo` is the paper's study:
nearest-centroid identity of each landmark vector, leave one patient out.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

__all__ = ["LANDMARK_BONES", "REGIONS", "LandmarkAtlas", "landmark_features", "landmark_offsets", "build_atlas", "locate", "decode_lopo", "default_atlas_path"]

#: which bone's model embeds each landmark
LANDMARK_BONES: dict[str, str] = {
    "medial_epicondyle": "femur", "lateral_epicondyle": "femur",
    "medial_posterior_condyle": "femur", "lateral_posterior_condyle": "femur",
    "medial_distal_condyle": "femur", "lateral_distal_condyle": "femur",
    "medial_tibial_plateau": "tibia", "lateral_tibial_plateau": "tibia", "tibial_tuberosity": "tibia",
    "patella_center": "patella",
}
#: the paper's anatomical regions (identity up to medial/lateral)
REGIONS: dict[str, str] = {
    "medial_epicondyle": "epicondyle", "lateral_epicondyle": "epicondyle",
    "medial_posterior_condyle": "posterior condyle", "lateral_posterior_condyle": "posterior condyle",
    "medial_distal_condyle": "distal condyle", "lateral_distal_condyle": "distal condyle",
    "medial_tibial_plateau": "tibial plateau", "lateral_tibial_plateau": "tibial plateau",
    "tibial_tuberosity": "tibial tuberosity", "patella_center": "patella",
}
MIN_SD_MM = 2.0  # floor of the prior's SD per axis
SHELL_VOXELS = 2  # voxels of shell around the bone searched too (landmarks on the surface)
PEAK_MM = 5.0  # the confidence counts the match weight within this distance of the answer
SEARCH_MM = 15.0  # the embedding is searched this far around the atlas's prior position
_ASSETS = Path(__file__).parent / "assets" / "landmarks"


def default_atlas_path(bone: str) -> Path:
    """The shipped atlas of ``bone``'s model (``assets/landmarks/<bone>.json``)."""
    p = _ASSETS / f"{bone}.json"
    if not p.is_file():
        raise FileNotFoundError(f"no landmark atlas ships for bone {bone!r} (have {sorted(x.stem for x in _ASSETS.glob('*.json'))})")
    return p


@dataclass
class LandmarkAtlas:
    """Per landmark: the unit centroid of the training patients' features at it, their
    similarities to it (how tight the atlas is), and the landmark's mean position and
    SD in the bone's anatomical frame (right-knee form, mm: the search prior).
    ``embedding_id`` (:func:`kneereg.register.embedding_id`) ties it to the 3-D embedding
    it was built from: a model with a new 2-D side and the same 3-D encoder keeps it."""

    bone: str
    embedding_id: str
    names: list[str]
    centroids: np.ndarray  # (L, d)
    self_similarity: list[list[float]]
    patients: int
    offsets: np.ndarray  # (L, 3) mean position in the anatomical frame (right-knee form)
    offsets_sd: np.ndarray  # (L, 3)
    similarity_weight: float = 0.0  # locate's default weight of the embedding against the prior

    def save(self, path: str | os.PathLike) -> None:
        from .io.atomic import atomic_path

        doc = {"format": "kneereg-landmark-atlas/1", "bone": self.bone, "embedding_id": self.embedding_id, "names": self.names,
               "centroids": np.round(self.centroids, 6).tolist(), "self_similarity": [[round(x, 5) for x in s] for s in self.self_similarity],
               "patients": self.patients, "offsets_mm": np.round(self.offsets, 3).tolist(), "offsets_sd_mm": np.round(self.offsets_sd, 3).tolist(),
               "similarity_weight": self.similarity_weight}
        with atomic_path(path) as tmp:
            Path(tmp).write_text(json.dumps(doc, indent=1))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "LandmarkAtlas":
        doc = json.loads(Path(path).read_text())
        if doc.get("format") != "kneereg-landmark-atlas/1":
            raise ValueError(f"{path}: not a kneereg landmark atlas")
        return cls(doc["bone"], doc["embedding_id"], list(doc["names"]), np.asarray(doc["centroids"], np.float32), doc["self_similarity"], int(doc["patients"]),
                   np.asarray(doc["offsets_mm"], np.float64), np.asarray(doc["offsets_sd_mm"], np.float64), float(doc.get("similarity_weight", 0.0)))


def _encode(model, hu: np.ndarray, labels: np.ndarray, spacing, origin, bone: str, label_values: Mapping[str, int] | None):
    """The prepared bone and its (1, d, G, G, G) feature grid."""
    return model.prepare_ct(hu, labels, spacing, origin, bone, label_values)


def _features_at(model, feat, sample, points_ct: np.ndarray) -> np.ndarray:
    import torch

    p = (np.asarray(points_ct, np.float64) - sample.centroid_ct).astype(np.float32)
    with torch.no_grad():
        f = model.point_features(feat, torch.from_numpy(p)[None])[0].numpy()
    return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)


def landmark_features(model, hu: np.ndarray, labels: np.ndarray, spacing, origin, landmarks_ct: Mapping[str, np.ndarray],
                      label_values: Mapping[str, int] | None = None) -> dict[str, np.ndarray]:
    """Unit 3-D-embedding vectors of ``model`` at the landmarks (CT frame mm) of its bone."""
    bone = str(model.config.bone)
    names = [n for n in landmarks_ct if LANDMARK_BONES.get(n) == bone]
    if not names:
        return {}
    sample, feat = _encode(model, hu, labels, spacing, origin, bone, label_values)
    f = _features_at(model, feat, sample, np.stack([landmarks_ct[n] for n in names]))
    return dict(zip(names, f))


def landmark_offsets(labels: np.ndarray, spacing, origin, landmarks_ct: Mapping[str, np.ndarray], bone: str,
                     label_values: Mapping[str, int] | None = None, side: str | None = None) -> dict[str, np.ndarray]:
    """The landmarks of ``bone`` in its anatomical frame (:mod:`kneereg.anatomy`,
    automatic), right-knee form (x negated on a left knee), mm."""
    frame, side = _bone_frame(labels, spacing, origin, bone, label_values, side)
    inv = np.linalg.inv(frame)
    sign = np.array([1.0 if side == "right" else -1.0, 1.0, 1.0])
    return {n: (inv @ np.append(v, 1.0))[:3] * sign for n, v in landmarks_ct.items() if LANDMARK_BONES.get(n) == bone}


def _bone_frame(labels, spacing, origin, bone, label_values, side):
    from .anatomy import anatomical_frames, knee_side
    from .data.bone import BONES

    table = dict(BONES if label_values is None else label_values)
    aff = np.diag([*np.broadcast_to(np.asarray(spacing, np.float64), (3,)), 1.0])
    aff[:3, 3] = np.asarray(origin, np.float64)
    side = side or knee_side(np.asarray(labels), aff, table)
    frames = anatomical_frames(np.asarray(labels), aff, {bone: table[bone]}, side)
    return frames[bone], side


def build_atlas(model, embedding_id: str, per_patient: Sequence[Mapping[str, np.ndarray]], offsets: Sequence[Mapping[str, np.ndarray]]) -> LandmarkAtlas:
    """The atlas of landmark features ``per_patient`` (from :func:`landmark_features`)
    and their anatomical-frame positions ``offsets`` (:func:`landmark_offsets`)."""
    names = sorted({n for p in per_patient for n in p}, key=list(LANDMARK_BONES).index)
    if not names:
        raise ValueError("build_atlas: no landmark features given")
    cents, selfs, mean, sd = [], [], [], []
    for n in names:
        v = np.stack([p[n] for p in per_patient if n in p])
        c = v.mean(0)
        c /= max(np.linalg.norm(c), 1e-12)
        cents.append(c)
        selfs.append(sorted(float(x) for x in v @ c))
        o = np.stack([p[n] for p in offsets if n in p])
        mean.append(o.mean(0))
        sd.append(o.std(0))
    return LandmarkAtlas(str(model.config.bone), embedding_id, names, np.stack(cents).astype(np.float32), selfs, len(per_patient), np.stack(mean), np.stack(sd))


def locate(model, atlas: LandmarkAtlas, hu: np.ndarray, labels: np.ndarray, spacing, origin,
           label_values: Mapping[str, int] | None = None, side: str | None = None, weight: float | None = None) -> dict[str, dict[str, object]]:
    """Each atlas landmark on a new CT: ``{name: {"xyz": CT-frame mm, "prior_xyz",
    "confidence", "similarity"}}``.

    The prior is the atlas's mean position in the bone's anatomical frame (built from
    the label map; ``side`` default :func:`kneereg.anatomy.knee_side`), with the atlas's
    SD per axis. Each voxel of the bone (and a ``SHELL_VOXELS`` shell) within
    ``SEARCH_MM`` of the prior scores ``weight * cosine(embedding, atlas centroid)``
    minus its squared prior z-distance / 2; the answer is the softmax-weighted mean. The
    embedding alone is not unique over a bone (other sites match a landmark's vector as
    well), hence the prior. ``weight`` (default the atlas's, chosen by leave-one-out on
    the training knees) 0 returns the prior itself. ``confidence``: the share of the
    weight within ``PEAK_MM`` of the answer (1 with the prior alone).
    """
    from scipy import ndimage

    from .data.bone import BONES

    bone = str(model.config.bone)
    if atlas.bone != bone:
        raise ValueError(f"atlas of the {atlas.bone} used with a {bone} model")
    w_sim = atlas.similarity_weight if weight is None else float(weight)
    table = dict(BONES if label_values is None else label_values)
    mask = np.asarray(labels) == table[bone]
    if not mask.any():
        raise ValueError(f"no voxel of the {bone} (label {table[bone]}) in the label map")
    sp = np.broadcast_to(np.asarray(spacing, np.float64), (3,))
    frame, side = _bone_frame(labels, spacing, origin, bone, label_values, side)
    sign = np.array([1.0 if side == "right" else -1.0, 1.0, 1.0])
    priors = [(frame @ np.append(atlas.offsets[i] * sign, 1.0))[:3] for i in range(len(atlas.names))]
    if w_sim == 0.0:
        return {n: {"xyz": p.tolist(), "prior_xyz": p.tolist(), "confidence": 1.0, "similarity": None} for n, p in zip(atlas.names, priors)}
    sample, feat = _encode(model, hu, labels, spacing, origin, bone, label_values)
    pts = np.argwhere(ndimage.binary_dilation(mask, iterations=SHELL_VOXELS)) * sp + np.asarray(origin, np.float64)
    half = (model.config.grid_size - 1) / 2 * model.config.grid_spacing
    pts = pts[np.all(np.abs(pts - sample.centroid_ct) <= half, axis=1)]  # inside the model's grid box
    out: dict[str, dict[str, object]] = {}
    for i, name in enumerate(atlas.names):
        prior = priors[i]
        near = np.linalg.norm(pts - prior, axis=1) <= SEARCH_MM
        if not near.any():
            out[name] = {"xyz": prior.tolist(), "prior_xyz": prior.tolist(), "confidence": 0.0, "similarity": None}
            continue
        cand = pts[near]
        sim = _features_at(model, feat, sample, cand) @ atlas.centroids[i]
        z = ((cand - prior) @ frame[:3, :3]) / np.maximum(atlas.offsets_sd[i], MIN_SD_MM)  # frame axes; SD per axis
        score = w_sim * sim - 0.5 * (z**2).sum(1)
        w = np.exp(score - score.max())
        w /= w.sum()
        xyz = (w[:, None] * cand).sum(0)
        conf = float(w[np.linalg.norm(cand - xyz, axis=1) <= PEAK_MM].sum())
        out[name] = {"xyz": xyz.tolist(), "prior_xyz": prior.tolist(), "confidence": conf, "similarity": float(sim[np.argmax(score)])}
    return out


def decode_lopo(per_patient: Sequence[Mapping[str, np.ndarray]], score: Sequence[int] | None = None) -> tuple[list[str], np.ndarray]:
    """Leave-one-patient-out nearest-centroid identity of every landmark vector: the
    landmark names and the (L, L) confusion counts (rows truth, columns decoded), over
    the patients ``score`` (default all; centroids always from all the others)."""
    names = sorted({n for p in per_patient for n in p}, key=list(LANDMARK_BONES).index)
    conf = np.zeros((len(names), len(names)), int)
    for k in range(len(per_patient)) if score is None else score:
        held = per_patient[k]
        rest = [p for j, p in enumerate(per_patient) if j != k]
        cents = []
        for n in names:
            v = np.stack([p[n] for p in rest if n in p])
            c = v.mean(0)
            cents.append(c / max(np.linalg.norm(c), 1e-12))
        C = np.stack(cents)
        for n, v in held.items():
            conf[names.index(n), int(np.argmax(C @ v))] += 1
    return names, conf


def add_landmarks_parser(sub) -> None:
    """``kneereg landmarks``: locate the landmarks on a new CT from its embedding."""
    p = sub.add_parser("landmarks", help="locate anatomical landmarks on a CT from the models' 3-D embedding (no clicking)")
    p.add_argument("--ct", required=True, help="CT: .nii/.nii.gz or DICOM series directory (HU)")
    p.add_argument("--labels", required=True, help="segmentation on the CT's grid")
    p.add_argument("--label", action="append", metavar="NAME=VALUE", help="map a bone to your label value, e.g. --label femur=12")
    p.add_argument("--bones", nargs="+", default=None, help="bones whose landmarks to locate (default: every bone with a model and an atlas)")
    p.add_argument("--out", required=True, help="landmarks JSON (world mm), readable by register --bone all --landmarks")
    p.set_defaults(func=_landmarks_main)


def _landmarks_main(a) -> int:
    from .cli import _finite_json, _parse_label_values
    from .io.atomic import atomic_path
    from .io.ct import load_ct
    from .models.model import CorrespondenceModel
    from .register import default_model_path, embedding_id

    ct = load_ct(a.ct, a.labels)
    values = _parse_label_values(a.label)
    bones = a.bones or sorted({b for b in LANDMARK_BONES.values() if (_ASSETS / f"{b}.json").is_file()})
    out: dict[str, object] = {}
    models: dict[str, str] = {}
    for bone in bones:
        atlas = LandmarkAtlas.load(default_atlas_path(bone))
        model = CorrespondenceModel.load(default_model_path(bone)).eval()
        mid = embedding_id(model)
        if mid != atlas.embedding_id:
            raise ValueError(f"the {bone} atlas was built for the 3-D embedding {atlas.embedding_id}, the shipped model's is {mid}: rebuild it (examples/landmark_study.py)")
        got = locate(model, atlas, ct.hu, ct.labels, ct.spacing, ct.origin, label_values=values)
        for name, r in got.items():
            xyz = ct.bone_to_world @ np.append(np.asarray(r["xyz"]), 1.0)
            out[name] = {**r, "xyz": xyz[:3].tolist()}
        models[bone] = mid
    doc = {"frame": "CT world (mm, NIfTI/DICOM affine as nibabel reports it)", "ct": str(a.ct), "landmarks": out, "embedding_ids": models,
           "confidence": "share of the atlas's training patients whose own landmark matched the atlas less well (kneereg.landmarks)"}
    with atomic_path(a.out) as tmp:
        Path(tmp).write_text(json.dumps(_finite_json(doc), indent=2, allow_nan=False))
    print(f"located {len(out)} landmarks; wrote {a.out}")
    return 0
