"""Metrics against closed forms; radiograph readers against the written pixels."""

import cv2
import numpy as np
import pytest

import kneereg
from kneereg.io.xray import read_radiograph
from kneereg.metrics import correspondence_accuracy, pose_errors, summarize


@pytest.fixture
def cloud():
    return np.random.default_rng(0).normal(0, 20, (500, 3))


def test_depth_and_in_plane_split(cloud):
    truth = kneereg.Pose.canonical_view(30.0, 700.0)
    centre = truth.apply(cloud.mean(0, keepdims=True))[0]
    ray = centre / np.linalg.norm(centre)
    depth_shift = kneereg.Pose(truth.R, truth.t + 4.0 * ray)
    e = pose_errors(cloud, depth_shift, truth)
    assert e.mtre == pytest.approx(4.0) and e.depth == pytest.approx(4.0) and e.in_plane == pytest.approx(0.0, abs=1e-9)
    side = np.cross(ray, [0, 1, 0])
    side /= np.linalg.norm(side)
    lateral = kneereg.Pose(truth.R, truth.t + 3.0 * side)
    e = pose_errors(cloud, lateral, truth)
    assert e.in_plane == pytest.approx(3.0) and e.depth == pytest.approx(0.0, abs=1e-9) and e.translation_mm == pytest.approx(3.0)


def test_rotation_error_and_mtre_of_a_rotation(cloud):
    truth = kneereg.Pose.canonical_view(0.0, 700.0)
    c = cloud.mean(0)
    # rotate by 10 deg about the centroid: mTRE = mean distance of points from the axis x angle chord
    R = kneereg.geometry.rotation_matrix([0, 0, np.deg2rad(10)])
    est = truth @ kneereg.Pose(R, c - R @ c)
    e = pose_errors(cloud, est, truth)
    assert e.rotation_deg == pytest.approx(10.0)
    r = np.linalg.norm((cloud - c)[:, :2], axis=1)
    assert e.mtre == pytest.approx((2 * np.sin(np.deg2rad(5)) * r).mean())
    assert e.translation_mm == pytest.approx(0.0, abs=1e-9)


def test_correspondence_accuracy_and_summary(cloud):
    proj = kneereg.Projector()
    truth = kneereg.Pose.canonical_view(0.0, 700.0)
    uv, _, _ = kneereg.project_points(cloud.astype(np.float32), truth, proj)
    noisy = uv.copy()
    noisy[:100] += 5.0  # 100 of 500 off by 7 px
    assert correspondence_accuracy(noisy, cloud, truth, proj) == pytest.approx(0.8)
    rows = [{"mtre": m, "in_plane": 0.5, "depth": m, "rotation_deg": 1.0, "translation_mm": m} for m in (1.0, 2.0, 8.0)]
    rows.append({"success": False, "mtre": 0.0, "in_plane": 0, "depth": 0, "rotation_deg": 0, "translation_mm": 0})
    s = summarize(rows)
    assert s["sr"] == 0.5 and s["median_mtre"] == 5.0 and s["mean_depth"] == 1.5
    # rows with "solved" are scored whatever the verdict; "success" is the verdict
    judged = [{**r, "solved": True, "success": ok} for r, ok in zip(rows[:3], (True, False, True))]
    j = summarize(judged)
    assert j["sr"] == 2 / 3 and j["reported"] == 2 / 3 and j["precision"] == 0.5 and j["recall"] == 0.5


def test_radiograph_formats(tmp_path):
    img = np.random.default_rng(1).random((32, 48))
    cv2.imwrite(str(tmp_path / "a16.png"), (img * 65535).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "a8.tif"), (img * 255).astype(np.uint8))
    np.save(tmp_path / "a.npy", img.astype(np.float32))
    r16 = read_radiograph(tmp_path / "a16.png")
    assert r16.image.shape == (32, 48) and r16.projector.shape == (32, 48)
    np.testing.assert_allclose(r16.image / 65535, img, atol=1e-4)
    np.testing.assert_allclose(read_radiograph(tmp_path / "a8.tif").image / 255, img, atol=1 / 255 + 1e-6)  # astype floors
    np.testing.assert_allclose(read_radiograph(tmp_path / "a.npy").image, img, atol=1e-6)
    with pytest.raises(ValueError, match="differs from the projector"):
        read_radiograph(tmp_path / "a.npy", kneereg.Projector(shape=(64, 64)))
    (tmp_path / "bad.png").write_bytes(b"nope")
    with pytest.raises(ValueError, match="decode"):
        read_radiograph(tmp_path / "bad.png")


def test_dicom_radiograph_tags_and_monochrome1(tmp_path):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    pixels = np.arange(20 * 30, dtype=np.uint16).reshape(20, 30)
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.1.1"  # DX
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(tmp_path / "x.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.Modality = "DX"
    ds.Rows, ds.Columns = 20, 30
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME1"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.DistanceSourceToDetector = 1100.0
    ds.ImagerPixelSpacing = [0.2, 0.15]  # row spacing (dv), column spacing (du)
    ds.PixelData = pixels.tobytes()
    ds.save_as(str(tmp_path / "x.dcm"), enforce_file_format=True)
    r = read_radiograph(tmp_path / "x.dcm")
    assert r.projector.sdd == 1100.0 and r.projector.pixel_spacing == (0.15, 0.2) and r.projector.shape == (20, 30)
    np.testing.assert_array_equal(r.image, pixels.max() - pixels)  # MONOCHROME1 inverted
