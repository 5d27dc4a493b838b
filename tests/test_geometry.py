"""Pose/Projector conventions against OpenCV and closed forms."""

import cv2
import numpy as np
import pytest

import kneereg
from kneereg.geometry import rotation_matrix


def test_rodrigues_matches_opencv():
    for w in ([0.3, -0.2, 1.1], [1e-9, 0, 0], [0, np.pi - 1e-3, 0]):
        R_cv, _ = cv2.Rodrigues(np.array(w, float))
        np.testing.assert_allclose(rotation_matrix(w), R_cv, atol=1e-12)
        np.testing.assert_allclose(kneereg.Pose.from_axis_angle(w).rotvec, w, atol=1e-7)


def test_pose_algebra():
    a = kneereg.Pose.from_axis_angle([0.1, 0.2, 0.3], [1, 2, 3])
    b = kneereg.Pose.from_euler_zxy([0.3, -0.4, 0.5], [4, 5, 6])
    x = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose((a @ b).apply(x), a.apply(b.apply(x)))
    np.testing.assert_allclose((a @ a.inverse()).matrix, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(kneereg.Pose.from_matrix(b.matrix).matrix, b.matrix)
    np.testing.assert_allclose(b.euler_zxy(), [0.3, -0.4, 0.5], atol=1e-12)


def test_projector_K_and_scaling():
    p = kneereg.Projector()
    np.testing.assert_allclose(p.K, [[625, 0, 63.5], [0, 625, 63.5], [0, 0, 1]])
    half = p.scaled(0.5)
    assert half.shape == (64, 64) and half.pixel_spacing == (3.2, 3.2)
    # a point projects to the same physical detector position at both resolutions
    X = np.array([12.0, -7.0, 700.0])
    u1 = (p.K @ X)[:2] / X[2]
    u2 = (half.K @ X)[:2] / X[2]
    np.testing.assert_allclose((u1 + 0.5) / 2 - 0.5, u2)


def test_canonical_views():
    ap = kneereg.Pose.canonical_view(0.0, 700.0)
    # anterior towards the source, superior up in the image (-v)
    np.testing.assert_allclose(ap.R @ [0, 1, 0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(ap.R @ [0, 0, 1], [0, -1, 0], atol=1e-12)
    lat = kneereg.Pose.canonical_view(90.0, 700.0)
    assert abs(abs((lat.R @ [1, 0, 0])[2]) - 1) < 1e-12
    assert ap.rotation_error_deg(lat) == pytest.approx(90.0)


def test_training_pose_sampler_ranges_and_seed():
    rng = np.random.default_rng(3)
    poses = [kneereg.sample_training_pose(rng, sod=700, azimuth_deg=90, tilt_deg=15, shift_mm=20, depth_jitter_mm=30) for _ in range(400)]
    ap = kneereg.Pose.canonical_view(0.0, 0.0)
    t = np.array([p.t for p in poses])
    assert np.all(np.abs(t[:, :2]) <= 20) and np.all(np.abs(t[:, 2] - 700) <= 30)
    # the long axis (bone +z) tilts at most 15 deg away from image-up (-y)
    up = np.array([p.R @ [0, 0, 1] for p in poses])
    tilt = np.degrees(np.arccos(np.clip(-up[:, 1], -1, 1)))
    assert tilt.max() <= 15 + 1e-9 and tilt.max() > 10
    total = np.array([ap.rotation_error_deg(p) for p in poses])
    assert total.max() <= 90 + 15 + 1e-6 and total.max() > 80
    again = kneereg.sample_training_pose(np.random.default_rng(3), sod=700, azimuth_deg=90, tilt_deg=15, shift_mm=20, depth_jitter_mm=30)
    np.testing.assert_array_equal(again.matrix, poses[0].matrix)
