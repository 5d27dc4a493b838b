"""CT loading (NIfTI, DICOM series), reorientation, resampling, cropping and the render CLI."""

import json

import nibabel as nib
import numpy as np
import pytest

import kneereg
from kneereg.cli import main
from kneereg.io.ct import CT, c_order, hu_to_mu, load_ct


def _world_consistent(ct: CT, original: np.ndarray, world_to_index) -> None:
    """Every loaded voxel holds the original value at the same world position."""
    rng = np.random.default_rng(0)
    idx = np.stack([rng.integers(0, n, 200) for n in ct.hu.shape], 1)
    world = (ct.affine @ np.c_[idx, np.ones(len(idx))].T).T[:, :3]
    src = np.rint(world_to_index(world)).astype(int)
    np.testing.assert_array_equal(ct.hu[tuple(idx.T)], original[tuple(src.T)])


def test_nifti_reoriented_to_ras(tmp_path):
    data = np.random.default_rng(1).integers(-1000, 2000, (12, 10, 8)).astype(np.int16)
    aff = np.array([[-0.8, 0, 0, 40.0], [0, 0, 2.0, -30.0], [0, -1.5, 0, 12.0], [0, 0, 0, 1]])  # LIP-ish
    nib.save(nib.Nifti1Image(data, aff), tmp_path / "ct.nii.gz")
    ct = load_ct(tmp_path / "ct.nii.gz")
    assert nib.aff2axcodes(ct.affine) == ("R", "A", "S")
    np.testing.assert_allclose(ct.spacing, [0.8, 2.0, 1.5])
    inv = np.linalg.inv(aff)
    _world_consistent(ct, data, lambda w: (inv @ np.c_[w, np.ones(len(w))].T).T[:, :3])
    np.testing.assert_allclose(ct.bone_to_world, np.eye(4), atol=1e-12)  # axis-aligned


def _write_dicom_series(directory, hu, spacing, origin, slope=1.0, intercept=-1024.0):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    series = generate_uid()
    rows, cols, n = hu.shape
    order = np.random.default_rng(2).permutation(n)  # files out of slice order
    for f, k in enumerate(order):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(str(directory / f"im{f:03d}.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = CTImageStorage
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.SeriesInstanceUID = series
        ds.Modality = "CT"
        ds.Rows, ds.Columns = rows, cols
        ds.PixelSpacing = [spacing[0], spacing[1]]
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.ImagePositionPatient = [origin[0], origin[1], origin[2] + k * spacing[2]]
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
        stored = np.round((hu[:, :, k] - intercept) / slope).astype(np.int16)
        ds.PixelData = stored.tobytes()
        ds.save_as(str(directory / f"im{f:03d}.dcm"), enforce_file_format=True)


def test_dicom_series_sorted_rescaled_and_placed(tmp_path):
    hu = 2 * np.random.default_rng(3).integers(-500, 750, (9, 7, 6)).astype(np.float32)  # even: slope 2 is exact
    dr, dc, dz = 0.7, 0.9, 2.5
    origin = np.array([-10.0, 20.0, 100.0])  # LPS of the first pixel of slice 0
    _write_dicom_series(tmp_path, hu, (dr, dc, dz), origin, slope=2.0, intercept=-1024.0)
    (tmp_path / "notes.txt").write_text("not dicom")
    ct = load_ct(tmp_path)
    assert ct.hu.shape == (7, 9, 6)  # (columns -> R, rows -> A, slices -> S)

    def to_index(w):  # RAS world -> (row, col, slice) of the original array
        lps = w * [-1, -1, 1]
        return np.c_[(lps[:, 1] - origin[1]) / dr, (lps[:, 0] - origin[0]) / dc, (lps[:, 2] - origin[2]) / dz]

    _world_consistent(ct, hu, to_index)


def test_corrupt_and_inconsistent_files(tmp_path):
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"this is not a nifti file")
    with pytest.raises(ValueError, match="bad.nii.gz"):
        load_ct(bad)
    with pytest.raises(FileNotFoundError):
        load_ct(tmp_path / "missing.nii.gz")
    with pytest.raises(ValueError, match="DICOM"):
        load_ct(tmp_path)  # a directory with no DICOM slices
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.int16), np.eye(4)), tmp_path / "ct.nii.gz")
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 5), np.uint8), np.eye(4)), tmp_path / "seg.nii.gz")
    with pytest.raises(ValueError, match="shape"):
        load_ct(tmp_path / "ct.nii.gz", tmp_path / "seg.nii.gz")
    shifted = np.eye(4)
    shifted[0, 3] = 5
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.uint8), shifted), tmp_path / "seg2.nii.gz")
    with pytest.raises(ValueError, match="affine"):
        load_ct(tmp_path / "ct.nii.gz", tmp_path / "seg2.nii.gz")
    ct = load_ct(tmp_path / "ct.nii.gz", label_map=None)
    with pytest.raises(ValueError, match="no label map"):
        ct.volume(label=1)


def test_hu_to_mu_crop_and_resample():
    np.testing.assert_allclose(hu_to_mu(np.array([-1000.0, 0.0, 1000.0, -2000.0])), [0.0, 0.02, 0.04, 0.0])
    hu = np.full((20, 20, 20), -1000, np.float32)
    labels = np.zeros((20, 20, 20), np.uint8)
    labels[5:9, 6:12, 10:15] = 1
    hu[labels == 1] = 1000
    ct = CT(hu, np.diag([1.0, 1.0, 2.0, 1.0]), labels)
    with pytest.raises(ValueError, match="label 2"):
        ct.crop_to_label(2)
    crop = ct.crop_to_label(1, margin_mm=2.0)
    assert crop.hu.shape == (8, 10, 7)
    # the crop's voxel (0,0,0) sits at the world position of original voxel (3, 4, 9)
    np.testing.assert_allclose(crop.affine[:3, 3], [3.0, 4.0, 18.0])
    iso = ct.resample(1.0)
    assert iso.hu.shape == (20, 20, 39)
    np.testing.assert_allclose(iso.spacing, [1.0, 1.0, 1.0])
    # same world extent of voxel centres, labels follow
    np.testing.assert_allclose(iso.affine @ [19, 19, 38, 1], ct.affine @ [19, 19, 19, 1])
    assert abs(int((iso.labels == 1).sum()) - 4 * 6 * 5 * 2) <= 4 * 6 * 2
    vol = ct.volume(label=1)
    assert vol.data.max() == pytest.approx(0.04) and (vol.data > 0).sum() == 120


def test_render_cli_writes_each_format(tmp_path):
    hu = np.full((40, 30, 50), -1000, np.int16)
    hu[10:30, 8:22, 5:45] = 800
    seg = (hu > 0).astype(np.uint8)
    nib.save(nib.Nifti1Image(hu, np.diag([1.5, 1.5, 1.5, 1])), tmp_path / "ct.nii.gz")
    nib.save(nib.Nifti1Image(seg, np.diag([1.5, 1.5, 1.5, 1])), tmp_path / "seg.nii.gz")
    assert main(["render", str(tmp_path / "ct.nii.gz"), "--view", "lateral", "--out", str(tmp_path / "lat.npy"), "--shape", "64", "64"]) == 0
    img = np.load(tmp_path / "lat.npy")
    assert img.shape == (64, 64) and img.max() > 0
    for name in ("ap.png", "ap.nii.gz", "ap.tif"):
        assert main(["render", str(tmp_path / "ct.nii.gz"), "--out", str(tmp_path / name), "--shape", "64", "64"]) == 0
        assert (tmp_path / name).stat().st_size > 0
    # a pose file in world coordinates gives the same image as the equivalent view
    ct = load_ct(tmp_path / "ct.nii.gz")
    from kneereg.cli import view_pose

    pose = view_pose(90.0, ct.volume().centre, 700.0)
    (tmp_path / "pose.json").write_text(json.dumps({"matrix": (pose.matrix @ np.linalg.inv(ct.bone_to_world)).tolist()}))
    assert main(["render", str(tmp_path / "ct.nii.gz"), "--pose", str(tmp_path / "pose.json"), "--out", str(tmp_path / "p.npy"), "--shape", "64", "64"]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "p.npy"), img, rtol=1e-5, atol=1e-6)
    assert main(["render", str(tmp_path / "ct.nii.gz"), "--label-map", str(tmp_path / "seg.nii.gz"), "--labels", "1", "--out", str(tmp_path / "bone.npy"), "--shape", "64", "64"]) == 0
    # errors are reported, not raised, and no partial file is left behind
    assert main(["render", str(tmp_path / "ct.nii.gz"), "--out", str(tmp_path / "x.jpg")]) == 2
    assert not list(tmp_path.glob("*.jpg")) and not list(tmp_path.glob(".x.jpg*"))
    (tmp_path / "badpose.json").write_text("{\"matrix\": [[1, 0], [0, 1]]}")
    assert main(["render", str(tmp_path / "ct.nii.gz"), "--pose", str(tmp_path / "badpose.json"), "--out", str(tmp_path / "y.npy")]) == 2


def test_a_float_ct_with_nan_is_refused_by_name_and_an_integer_one_loads(tmp_path):
    """Integer voxels skip the finiteness scan (they cannot be NaN); float ones are scanned."""
    data = np.full((6, 5, 4), 40.0, np.float32)
    data[2, 3, 1] = np.nan
    nib.save(nib.Nifti1Image(data, np.eye(4)), tmp_path / "nan.nii.gz")
    with pytest.raises(ValueError, match=r"nan\.nii\.gz: CT contains NaN or inf"):
        load_ct(tmp_path / "nan.nii.gz")
    nib.save(nib.Nifti1Image(np.full((6, 5, 4), -1000, np.int16), np.eye(4)), tmp_path / "int.nii.gz")
    ct = load_ct(tmp_path / "int.nii.gz")
    assert ct.hu.dtype == np.float32 and ct.hu.flags["C_CONTIGUOUS"] and np.all(ct.hu == -1000.0)


@pytest.mark.parametrize("order", ["C", "F"])
def test_c_order_equals_numpys_copy_for_every_axis_order_and_flip(order):
    """The slice-wise copy to C order gives numpy's ``ascontiguousarray`` exactly, for
    every permutation and flip of a C- or Fortran-ordered block (a reoriented NIfTI)."""
    import itertools

    base = np.asarray(np.random.default_rng(0).integers(-1000, 2000, (7, 5, 6)), dtype=np.int16, order=order)
    for perm in itertools.permutations(range(3)):
        for flips in itertools.product([1, -1], repeat=3):
            view = base.transpose(perm)[:: flips[0], :: flips[1], :: flips[2]]
            got = c_order(view, np.float32)
            assert got.flags.c_contiguous and got.dtype == np.float32
            np.testing.assert_array_equal(got, np.ascontiguousarray(view, dtype=np.float32))
    done = np.zeros((2, 3, 4), np.float32)
    assert c_order(done, np.float32) is done  # already C-ordered float32: no copy
