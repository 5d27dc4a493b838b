"""Point sampling and projection labels against OpenCV and statistics."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

import kneereg


def test_projection_equals_cv2_project_points(projector, oblique_pose):
    pts = np.random.default_rng(0).uniform(-40, 40, (500, 3)).astype(np.float32)
    uv, depth, pix = kneereg.project_points(pts, oblique_pose, projector)
    rvec, _ = cv2.Rodrigues(oblique_pose.R)
    ref, _ = cv2.projectPoints(pts.astype(np.float64), rvec, oblique_pose.t, projector.K, None)
    np.testing.assert_allclose(uv, ref[:, 0], atol=1e-6)
    np.testing.assert_allclose(depth, oblique_pose.apply(pts)[:, 2], atol=1e-4)
    h, w = projector.shape
    r = np.round(uv).astype(int)
    inside = (r[:, 0] >= 0) & (r[:, 0] < w) & (r[:, 1] >= 0) & (r[:, 1] < h)
    assert inside.sum() > 100 and (~inside).sum() > 10
    np.testing.assert_array_equal(pix[inside], r[inside, 1] * w + r[inside, 0])
    assert np.all(pix[~inside] == -1)


def test_every_point_in_exactly_its_pixels_positive_set(projector):
    vol = kneereg.Volume(np.random.default_rng(1).random((20, 20, 20), dtype=np.float32), 3.0)
    pts = kneereg.sample_points(vol, 20000, seed=5)
    poses = [kneereg.Pose.canonical_view(a, 700.0) for a in (0.0, 60.0)]
    indptr, indices = kneereg.positive_sets(pts, poses, projector)
    npix = projector.height * projector.width
    assert indptr.shape == (2 * npix + 1,) and indptr[0] == 0 and np.all(np.diff(indptr) >= 0)
    for b, pose in enumerate(poses):
        _, _, pix = kneereg.project_points(pts, pose, projector)
        rows = np.repeat(np.arange(npix), np.diff(indptr[b * npix : (b + 1) * npix + 1]))
        members = indices[indptr[b * npix] : indptr[(b + 1) * npix]]
        np.testing.assert_array_equal(pix[members], rows)
        assert np.sort(members).tolist() == np.flatnonzero(pix >= 0).tolist()


def test_sampling_follows_density_chi_square():
    # two-density phantom: left half density 1, right half density 3
    data = np.ones((10, 10, 10), np.float32)
    data[5:] = 3.0
    vol = kneereg.Volume(data, 1.0)
    n = 40000
    pts = kneereg.sample_points(vol, n, seed=11)
    idx = np.round((pts - vol.origin) / vol.spacing).astype(int)
    assert idx.min() >= 0 and idx.max() <= 9
    counts = np.bincount(np.ravel_multi_index(idx.T, data.shape), minlength=1000)
    expected = data.ravel() / data.sum() * n
    chi2 = ((counts - expected) ** 2 / expected).sum()
    # 999 dof: mean 999, sd ~44.7; 1200 is > 4 sd
    assert chi2 < 1200, chi2
    assert abs(counts[500:].sum() / n - 0.75) < 0.01
    # jitter covers the voxel: offsets from voxel centres are ~U(-0.5, 0.5)
    off = (pts - vol.origin) / vol.spacing - idx
    assert np.abs(off).max() <= 0.5 + 1e-5 and abs(off.std() - np.sqrt(1 / 12)) < 0.01


def test_sampling_seed_and_labels():
    rng = np.random.default_rng(2)
    vol = kneereg.Volume(rng.random((8, 8, 8), dtype=np.float32), 2.0)
    lm = rng.integers(0, 3, (8, 8, 8)).astype(np.uint8)
    a, la = kneereg.sample_points(vol, 300, seed=4, label_map=lm, label=2)
    b, lb = kneereg.sample_points(vol, 300, seed=4, label_map=lm, label=2)
    np.testing.assert_array_equal(a, b)
    assert np.all(la == 2)
    idx = np.round((a - vol.origin) / vol.spacing).astype(int)
    assert np.all(lm[tuple(idx.T)] == 2)
    c = kneereg.sample_points(vol, 300, seed=5)
    assert not np.array_equal(a, c)


def test_sampling_is_identical_across_thread_counts():
    code = "import kneereg, numpy as np; v = kneereg.Volume(np.random.default_rng(0).random((16,16,16), dtype=np.float32)); print(kneereg.sample_points(v, 1000, seed=3).tobytes().hex()[:400])"
    outs = {
        n: subprocess.run([sys.executable, "-c", code], env={"RAYON_NUM_THREADS": str(n), "PATH": ""}, capture_output=True, text=True, check=True).stdout
        for n in (1, 2)
    }
    assert outs[1] == outs[2] and len(outs[1]) > 100


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda v: kneereg.sample_points(v, 0), "n"),
        (lambda v: kneereg.sample_points(v, -5), "n"),
        (lambda v: kneereg.sample_points(kneereg.Volume(np.zeros((4, 4, 4), np.float32)), 10), "attenuation"),
        (lambda v: kneereg.sample_points(v, 10, label_map=np.zeros((4, 4, 4), np.uint8), label=1), "label 1"),
        (lambda v: kneereg.sample_points(v, 10, label_map=np.zeros((3, 4, 4), np.uint8)), "shape"),
        (lambda v: kneereg.sample_points(v, 10, label=1), "label_map"),
        (lambda v: kneereg.project_points(np.zeros((5, 2)), kneereg.Pose(), kneereg.Projector()), "points"),
        (lambda v: kneereg.positive_sets(np.full((5, 3), np.nan), kneereg.Pose(), kneereg.Projector()), "NaN"),
    ],
)
def test_bad_label_inputs(call, match):
    vol = kneereg.Volume(np.ones((4, 4, 4), np.float32))
    with pytest.raises(ValueError, match=match):
        call(vol)
