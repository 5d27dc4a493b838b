"""Bone identity through the correspondence (kneereg.identity): point labels against the
label map, the consistency's closed form, the single-bone truth against kneereg.segment's,
and the shipped whole-knee model end to end (CLI included)."""

from __future__ import annotations

import numpy as np
import pytest

from kneereg.data.bone import BONES, prepare_bone
from kneereg.geometry import Pose, Projector
from kneereg.identity import identity_consistency, match_every_pixel, point_labels, single_bone_truth, transfer_labels
from kneereg.io.ct import CT
from kneereg.labels import sample_points
from kneereg.outcome import PreparedCT
from kneereg.phantom import make_knee
from kneereg.register import Registrar, shipped_models
from kneereg.segment import projected_labels


@pytest.fixture(scope="module")
def scene():
    k = make_knee(900_204, spacing=2.0, soft_tissue=False)
    ct = CT.from_grid(k.hu, k.spacing, k.origin, k.labels, source="knee")
    sample = prepare_bone(k.hu, k.labels, k.spacing, k.origin, "knee", grid_size=64, grid_spacing=4.0, units="hu")
    return ct, sample


def test_point_labels_are_the_label_map_under_each_point(scene) -> None:
    """Points sampled from the knee's density lie on bone voxels; each point's label is
    the CT label value at its world position (read independently from the full CT grid)."""
    ct, sample = scene
    pts = sample_points(sample.volume, 3000, seed=1)
    prep = PreparedCT(sample, pts, np.zeros((len(pts), 4), np.float32), "k")
    lab = point_labels(prep)
    world = pts + sample.centroid_ct  # prepared frame -> CT frame (= world here)
    ijk = np.rint((world - ct.origin) / ct.spacing).astype(int)
    ref = ct.labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    assert (lab > 0).mean() > 0.99 and set(np.unique(lab)) <= set(BONES.values())
    assert (lab == ref).mean() > 0.99  # nearest-voxel rounding at bone borders only
    assert len(set(np.unique(lab))) == 4


def test_consistency_and_transfer_closed_form() -> None:
    """Three single-bone pixels, two routed to the right bone: 2/3. The transfer gates
    on the foreground probability, the consistency does not."""
    match = {"uv": np.array([[0, 0], [1, 0], [2, 0], [3, 0]], float), "point_index": np.array([0, 1, 1, 2]),
             "confidence": np.array([[0.9, 0.9, 0.2, 0.9]])}
    labels_of_points = np.array([1, 2, 4], np.uint8)
    truth = np.array([[1, 1, 2, 0]], np.uint8)
    count = np.array([[1, 1, 1, 2]])
    assert identity_consistency(match, labels_of_points, truth, count) == pytest.approx(2 / 3)
    np.testing.assert_array_equal(transfer_labels(match, labels_of_points, (1, 4)), [[1, 2, 0, 4]])
    np.testing.assert_array_equal(transfer_labels(match, labels_of_points, (1, 4), min_confidence=None), [[1, 2, 2, 4]])
    with pytest.raises(ValueError, match="no single-bone pixel"):
        identity_consistency(match, labels_of_points, truth, np.zeros_like(count))


def test_single_bone_truth_matches_the_ct_projection(scene) -> None:
    """The prepared knee's own per-bone projection agrees with kneereg.segment's
    projected labels of the CT at the same pose (two independent constructions)."""
    ct, sample = scene
    proj = Projector()
    pose = Pose.canonical_view(70.0, 700.0)
    truth, count = single_bone_truth(PreparedCT(sample, np.zeros((1, 3), np.float32), np.zeros((1, 4), np.float32), "k"), pose, proj)
    cam = pose.matrix @ sample.ct_to_bone @ np.linalg.inv(ct.bone_to_world)  # world -> camera
    ref, ref_count = projected_labels(ct, {b: cam for b in BONES}, proj, BONES)
    assert (count == 1).sum() > 1000
    assert (truth == ref).mean() > 0.995 and (count == ref_count).mean() > 0.995


@pytest.mark.skipif("knee" not in shipped_models(), reason="no whole-knee model shipped")
def test_the_shipped_whole_knee_model_separates_the_bones(scene, tmp_path, capsys) -> None:
    """On an unseen procedural knee, most single-bone pixels' nearest CT point lies on
    the pixel's bone, and ``kneereg segment --model`` writes those labels."""
    import cv2
    import nibabel as nib

    from kneereg.cli import main
    from kneereg.register import default_model_path

    ct, _ = scene
    knee = Registrar(default_model_path("knee"), verification=None, refine_volume="attenuation")
    prep = knee.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, "knee")
    proj = Projector()
    pose = Pose.canonical_view(70.0, 700.0)
    from kneereg.drr import render_drr

    image = render_drr(prep.bone.volume, pose, proj)
    truth, count = single_bone_truth(prep, pose, proj)
    m = match_every_pixel(knee, image, proj, prep)
    assert len(m["uv"]) == proj.shape[0] * proj.shape[1]
    assert identity_consistency(m, point_labels(prep), truth, count) > 0.7
    # the CLI: the same image as a .npy radiograph, the CT as NIfTI
    nib.save(nib.Nifti1Image(ct.hu.astype(np.int16), ct.affine), tmp_path / "ct.nii.gz")
    nib.save(nib.Nifti1Image(ct.labels, ct.affine), tmp_path / "seg.nii.gz")
    np.save(tmp_path / "ap.npy", image)
    rc = main(["segment", "--ct", str(tmp_path / "ct.nii.gz"), "--labels", str(tmp_path / "seg.nii.gz"), "--xray", str(tmp_path / "ap.npy"),
               "--model", str(default_model_path("knee")), "--out", str(tmp_path / "seg.png")])
    seg = cv2.imread(str(tmp_path / "seg.png"), cv2.IMREAD_UNCHANGED)
    assert rc == 0 and seg.dtype == np.uint8 and set(np.unique(seg)) <= {0, *BONES.values()}
    single = count == 1
    assert (seg[single] == truth[single]).mean() > 0.6
    # the default is the shipped whole-knee model; --per-bone the one-model-per-bone transfer
    base = ["segment", "--ct", str(tmp_path / "ct.nii.gz"), "--labels", str(tmp_path / "seg.nii.gz"), "--xray", str(tmp_path / "ap.npy")]
    assert main(base + ["--out", str(tmp_path / "default.png")]) == 0
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "default.png"), cv2.IMREAD_UNCHANGED), seg)
    assert main(base + ["--per-bone", "--out", str(tmp_path / "per_bone.png")]) == 0
    per_bone = cv2.imread(str(tmp_path / "per_bone.png"), cv2.IMREAD_UNCHANGED)
    assert (per_bone[single] == truth[single]).mean() > 0.6
    # a single-bone model is bad input: exit 2, naming what was expected, no file written
    assert main(base + ["--model", str(default_model_path("femur")), "--out", str(tmp_path / "x.png")]) == 2
    assert "a whole-knee model (bone 'knee') is expected" in capsys.readouterr().err and not (tmp_path / "x.png").exists()
