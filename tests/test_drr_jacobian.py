"""The DRR's derivative pass (render_drr_jacobian) against central differences of the
slice-march renders it differentiates, and the refinement that uses it."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from kneereg import Pose, Projector, Volume, _core, render_drr
from kneereg.drr import render_drr_jacobian
from kneereg.geometry import rotation_matrix
from kneereg.refine import refine_pose

PROJ = Projector(shape=(48, 40), pixel_spacing=(2.0, 2.0), principal_point=(19.5, 23.5))
CENTRE = np.array([3.0, -2.0, 5.0])


def _smooth_volume() -> Volume:
    """A smooth random blob on an anisotropic grid, zero on its border."""
    rng = np.random.default_rng(1)
    d = np.zeros((40, 48, 56), np.float32)
    d[6:34, 6:42, 6:50] = gaussian_filter(rng.random((28, 36, 44)), 2.0) * 0.05
    d = gaussian_filter(d, 1.0).astype(np.float32)
    for ax in range(3):
        d = np.moveaxis(d, ax, 0)
        d[:2] = 0
        d[-2:] = 0
        d = np.moveaxis(d, 0, ax)
    return Volume(np.ascontiguousarray(d), (1.0, 0.9, 1.1), origin=(-20.0, -21.0, -30.0))


def _moved(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``T`` after the motion the pass differentiates: camera points ``y -> c + exp(w) (y - c) + d``."""
    R, t = T[:3, :3], T[:3, 3]
    Rw = rotation_matrix(delta[:3])
    c = R @ CENTRE + t
    out = np.eye(4)
    out[:3, :3] = Rw @ R
    out[:3, 3] = c + delta[3:] - out[:3, :3] @ CENTRE
    return out


def _pose(azimuth: float) -> np.ndarray:
    T = Pose.canonical_view(azimuth).matrix.copy()
    T[:3, :3] = rotation_matrix(np.array([0.1, 0.2, -0.1])) @ T[:3, :3]
    T[:3, 3] += [3.0, -4.0, 10.0]
    return T


@pytest.mark.parametrize("azimuth", [0.0, 30.0, 75.0])  # dominant axis changes across these views
def test_the_derivative_pass_matches_central_differences_of_the_slice_march(azimuth):
    vol = _smooth_volume()
    T = _pose(azimuth)
    J = render_drr_jacobian(vol, T, PROJ, CENTRE)
    assert J.shape == (6, 48, 40) and J.dtype == np.float32
    for k in range(6):
        h = 1e-3 if k < 3 else 0.05  # rad, mm
        e = np.zeros(6)
        e[k] = h
        fd = (render_drr(vol, _moved(T, e), PROJ, "slices") - render_drr(vol, _moved(T, -e), PROJ, "slices")) / (2 * h)
        assert np.abs(fd).sum() > 0
        assert np.abs(J[k] - fd).sum() / np.abs(fd).sum() < 0.03, k  # measured 0.1-2.3%


def test_batches_misses_and_bad_input():
    vol = _smooth_volume()
    T = _pose(0.0)
    away = T.copy()
    away[:3, 3] += [500.0, 0.0, 0.0]  # the volume leaves the view
    J = render_drr_jacobian(vol, np.stack([T, away]), PROJ, CENTRE)
    assert J.shape == (2, 6, 48, 40)
    np.testing.assert_array_equal(J[0], render_drr_jacobian(vol, T, PROJ, CENTRE))
    assert not J[1].any()
    assert not render_drr_jacobian(Volume(np.zeros((4, 4, 4), np.float32)), T, PROJ, CENTRE).any()
    with pytest.raises(ValueError, match="centre"):
        render_drr_jacobian(vol, T, PROJ, [1.0, 2.0])
    with pytest.raises(ValueError, match="centre"):
        render_drr_jacobian(vol, T, PROJ, [1.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="volume"):
        render_drr_jacobian(vol.data, T, PROJ, CENTRE)
    # a non-finite voxel on a ray (Volume refuses them, so through the core directly)
    bad = vol.data.copy()
    bad[20, 24, 28] = np.inf
    _, spacing, origin = vol.core_args()
    with pytest.raises(ValueError, match="NaN or inf"):
        _core.render_drr_jacobian(bad, spacing, origin, T[None], *PROJ.core_args(), tuple(CENTRE))


def test_the_analytic_jacobian_refines_like_the_probes():
    """From 5 deg / 5 mm both Jacobians reach the truth in two views (in one view, in
    plane: this blob's depth is weak), the analytic one with far fewer renders."""
    vol = _smooth_volume()
    proj = Projector(shape=(64, 64), pixel_spacing=(1.6, 1.6))
    truth = Pose.canonical_view(20.0)
    lateral = Pose.canonical_view(110.0)
    view = (lateral @ truth.inverse()).matrix
    imgs = [render_drr(vol, truth, proj), render_drr(vol, lateral, proj)]
    start = Pose.from_matrix(_moved(truth.matrix, np.array([0.05, -0.04, 0.06, 3.0, -2.0, 4.0])))
    pts = np.argwhere(vol.data > 0.5 * vol.data.max())[::50] * vol.spacing + vol.origin
    err = lambda p: float(np.linalg.norm(p.apply(pts) - truth.apply(pts), axis=1).mean())  # noqa: E731
    assert err(start) > 4.0
    for method in ("central", "analytic"):
        two = refine_pose(imgs, vol, start, [proj, proj], [np.eye(4), view], jacobian=method)
        assert two.success and err(two.pose) < 0.05, (method, two.reason, err(two.pose))
        one = refine_pose(imgs[0], vol, start, proj, jacobian=method)
        assert one.success and np.abs(one.pose.t[:2] - truth.t[:2]).max() < 0.2, (method, one.pose.t - truth.t)  # measured < 0.12 mm
        if method == "analytic":
            assert two.renders < 0.6 * central_renders  # measured 102 / 256
        central_renders = two.renders
    # one damped step per iteration (a tracked frame's refinement) from a closer start
    near = Pose.from_matrix(_moved(truth.matrix, np.array([0.02, -0.01, 0.02, 1.0, -1.0, 1.5])))
    fast = refine_pose(imgs, vol, near, [proj, proj], [np.eye(4), view], jacobian="analytic", candidates=1)
    assert fast.success and err(fast.pose) < 0.05, err(fast.pose)
    # ... rendering the moving bone by the slab march (tracked frames) against Siddon images
    slab = refine_pose(imgs, vol, near, [proj, proj], [np.eye(4), view], jacobian="analytic", candidates=1, render_method="slabs")
    assert slab.success and err(slab.pose) < 0.1, err(slab.pose)  # measured 0.04 mm (Siddon 0.0003)
    with pytest.raises(ValueError, match="render_method"):
        refine_pose(imgs[0], vol, start, proj, render_method="raycast")
    with pytest.raises(ValueError, match="jacobian"):
        refine_pose(imgs[0], vol, start, proj, jacobian="forward")
    with pytest.raises(ValueError, match="candidates"):
        refine_pose(imgs[0], vol, start, proj, candidates=2)
