"""Segmentation transfer: the projected-label truth against a per-bone render, the score's
closed form, and a real transfer through the shipped models on an unseen phantom."""

from __future__ import annotations

import numpy as np
import pytest

from kneereg.data.bone import BONES
from kneereg.drr import render_drr
from kneereg.geometry import Pose, Projector
from kneereg.io.ct import CT
from kneereg.phantom import make_knee
from kneereg.register import Registrar, default_model_path, shipped_models
from kneereg.segment import projected_labels, segment_radiograph, single_bone_accuracy


@pytest.fixture(scope="module")
def scene():
    k = make_knee(900_202, spacing=2.0, soft_tissue=False)
    ct = CT.from_grid(k.hu, k.spacing, k.origin, k.labels, source="knee")
    centre = np.argwhere(k.labels == 1).mean(0) * np.asarray(k.spacing) + k.origin
    shift = np.eye(4)
    shift[:3, 3] = -centre
    return ct, Pose.canonical_view(70.0, 700.0).matrix @ shift, Projector()


def test_projected_labels_count_the_bones_on_each_ray(scene) -> None:
    ct, cam, proj = scene
    lab, count = projected_labels(ct, {b: cam for b in BONES}, proj, BONES)
    for b, v in BONES.items():
        own = render_drr(ct.volume(label=v), Pose.from_matrix(cam @ ct.bone_to_world), proj) > 0
        assert np.all(lab[own & (count == 1)] == v)
        assert not np.any(lab[~own] == v)
    assert (count > 1).any() and np.all(lab[count > 1] == 0)


def test_single_bone_accuracy_is_the_share_of_right_single_bone_pixels() -> None:
    truth = np.array([[1, 1, 2, 0]], np.uint8)
    count = np.array([[1, 1, 1, 2]])
    pred = np.array([[1, 2, 2, 4]], np.uint8)
    assert single_bone_accuracy(pred, truth, count) == pytest.approx(2 / 3)
    with pytest.raises(ValueError):
        single_bone_accuracy(pred, truth, np.zeros_like(count))


def test_transfer_through_the_models_labels_most_single_bone_pixels(scene) -> None:
    ct, cam, proj = scene
    bones = [b for b in ("femur", "tibia", "patella") if b in shipped_models()]
    regs = {b: Registrar(default_model_path(b), verification=None, refine_volume="attenuation") for b in bones}
    prep = {b: r.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, b) for b, r in regs.items()}
    image = render_drr(ct.volume(), Pose.from_matrix(cam @ ct.bone_to_world), proj)
    seg, probs = segment_radiograph(image, proj, regs, prep, BONES)
    truth, count = projected_labels(ct, {b: cam for b in bones}, proj, BONES)
    assert set(probs) == set(bones) and seg.dtype == np.uint8
    assert set(np.unique(seg)) <= {0, *(BONES[b] for b in bones)}
    assert single_bone_accuracy(seg, truth, count) > 0.7
