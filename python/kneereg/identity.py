"""Bone identity through the correspondence (paper 4.4): a whole-knee model's matches
carry the CT's segmentation onto the radiograph with no bone label.

A whole-knee model (``bone: knee``) embeds the points of every bone in one space. Each
pixel's nearest CT point lies on some bone; that bone's label value is the pixel's
label. The paper's *2D-3D bone-identity consistency* is the share of single-bone
pixels (exactly one bone's projected labels on the pixel's ray, see
:func:`kneereg.segment.projected_labels`) whose nearest 3-D match lies on that bone.
Every single-bone pixel counts, whatever the model's foreground head says: the score
measures the embedding, not the foreground detector.
"""

from __future__ import annotations

import numpy as np

from .geometry import Projector
from .outcome import PreparedCT

__all__ = ["point_labels", "match_every_pixel", "transfer_labels", "identity_consistency", "single_bone_truth"]


def point_labels(ct: PreparedCT) -> np.ndarray:
    """``(N,)`` uint8: the label value of the bone voxel under each of ``ct``'s points
    (prepared frame; the nearest voxel of the native-resolution label map, 0 outside)."""
    vol = ct.bone.volume
    idx = np.rint((np.asarray(ct.points, np.float64) - vol.origin) / vol.spacing).astype(np.int64)
    shape = np.asarray(ct.bone.label_map.shape)
    inside = ((idx >= 0) & (idx < shape)).all(1)
    out = np.zeros(len(idx), np.uint8)
    i = idx[inside]
    out[inside] = ct.bone.label_map[i[:, 0], i[:, 1], i[:, 2]]
    return out


def match_every_pixel(registrar, image: np.ndarray, projector: Projector, ct: PreparedCT) -> dict:
    """``registrar.match`` over every pixel of ``image`` (no confidence gate, no cap)."""
    h, w = projector.shape
    return registrar.match(image, projector, ct, min_confidence=0.0, max_pixels=h * w)


def transfer_labels(match: dict, labels_of_points: np.ndarray, shape: tuple[int, int],
                    min_confidence: float | None = 0.5) -> np.ndarray:
    """``(H, W)`` uint8 label image: each matched pixel gets the label value of its
    matched point; pixels whose foreground probability is ``<= min_confidence`` (or
    that have no match) get 0. ``min_confidence=None`` labels every matched pixel."""
    h, w = shape
    out = np.zeros((h, w), np.uint8)
    uv = np.asarray(match["uv"]).astype(np.int64)
    if len(uv):
        out[uv[:, 1], uv[:, 0]] = labels_of_points[np.asarray(match["point_index"])]
    if min_confidence is not None:
        out[np.asarray(match["confidence"]) <= min_confidence] = 0
    return out


def identity_consistency(match: dict, labels_of_points: np.ndarray, truth: np.ndarray, count: np.ndarray) -> float:
    """The paper's 2D-3D bone-identity consistency of one image: the share of
    single-bone pixels (``count == 1``) whose matched point lies on the bone ``truth``
    names there. ``match`` must cover every pixel (:func:`match_every_pixel`)."""
    single = count == 1
    if not single.any():
        raise ValueError("identity_consistency: no single-bone pixel in the image")
    routed = transfer_labels(match, labels_of_points, truth.shape, min_confidence=None)
    return float((routed[single] == truth[single]).mean())


def single_bone_truth(ct: PreparedCT, pose, projector: Projector) -> tuple[np.ndarray, np.ndarray]:
    """``(labels uint8, count)`` of a prepared whole-knee CT at ``pose`` (prepared frame
    -> camera): each bone's voxels projected on their own
    (:func:`kneereg.segment.project_labels`)."""
    from .segment import project_labels
    from .volume import Volume

    vol, lab = ct.bone.volume, ct.bone.label_map
    return project_labels(((v, Volume(np.where(lab == v, vol.data, 0).astype(np.float32), vol.spacing, vol.origin), pose) for v in ct.bone.labels), projector)
