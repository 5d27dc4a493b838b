import numpy as np
import pytest

import kneereg


@pytest.fixture
def projector() -> kneereg.Projector:
    return kneereg.Projector(sdd=1000.0, pixel_spacing=(1.6, 1.6), shape=(64, 64))


@pytest.fixture
def oblique_pose() -> kneereg.Pose:
    return kneereg.Pose.from_axis_angle([0.35, -0.6, 0.25], [4.0, -3.0, 700.0])


def box_chord(src: np.ndarray, det: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Chord length (mm) of segments src->det[k] through the box [lo, hi] (slab method)."""
    d = det - src  # (N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (lo - src) / d
        t1 = (hi - src) / d
    tmin = np.nanmax(np.where(np.isfinite(t0), np.minimum(t0, t1), -np.inf), axis=1)
    tmax = np.nanmin(np.where(np.isfinite(t0), np.maximum(t0, t1), np.inf), axis=1)
    tmin, tmax = np.clip(tmin, 0, 1), np.clip(tmax, 0, 1)
    return np.clip(tmax - tmin, 0, None) * np.linalg.norm(d, axis=1)


def pixel_rays(pose: kneereg.Pose, projector: kneereg.Projector) -> tuple[np.ndarray, np.ndarray]:
    """Source (3,) and detector points (H*W, 3) of every pixel, in the bone frame."""
    h, w = projector.shape
    v, u = np.mgrid[0:h, 0:w]
    cu, cv = projector.principal_point
    du, dv = projector.pixel_spacing
    det_c = np.stack([(u.ravel() - cu) * du, (v.ravel() - cv) * dv, np.full(h * w, projector.sdd)], 1)
    inv = pose.inverse()
    return inv.t, inv.apply(det_c)


#: detectors for image-agreement tests against peers: centred, and an off-centre principal
#: point with du != dv and H != W (catches u/v and x0/y0 swaps)
AGREEMENT_PROJECTORS = {
    "centred": kneereg.Projector(sdd=1000.0, pixel_spacing=(1.6, 1.6), shape=(64, 64)),
    "off-centre": kneereg.Projector(sdd=1100.0, pixel_spacing=(1.6, 1.3), shape=(48, 72), principal_point=(22.0, 31.5)),
}
OBLIQUE = kneereg.Pose.from_axis_angle([0.4, -1.1, 0.7], [5.0, -8.0, 650.0])


def agreement_volume(zero_border: bool = False) -> kneereg.Volume:
    """Random per voxel (a half-voxel shift or a transposed axis changes every pixel),
    an off-centre dense block (a flip moves it), anisotropic, off-centre origin;
    ``zero_border``: a one-voxel empty rim (for interpolants that differ at the faces)."""
    rng = np.random.default_rng(7)
    data = rng.uniform(0.0, 0.03, size=(40, 48, 56)).astype(np.float32)  # (I, J, K), 1/mm
    if zero_border:
        data = np.zeros((40, 48, 56), np.float32)
        data[1:-1, 1:-1, 1:-1] = rng.uniform(0.0, 0.03, size=(38, 46, 54))
    data[4:12, 30:40, 38:50] += 0.1  # dense block near the (-i, +j, +k) corner
    return kneereg.Volume(data, spacing=(1.0, 1.2, 0.9), origin=(-25.0, -20.0, -30.0))


def rel_l2(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def assert_images_agree(ours: np.ndarray, ref: np.ndarray, max_rel_l2: float, min_corr: float) -> None:
    """Two renders of the same scene agree: shape, coverage, relative L2, correlation, max error."""
    assert ours.shape == ref.shape
    assert (ref > 0).mean() > 0.3, "the volume should cover a good part of the image"
    rel, c = rel_l2(ours, ref), corr(ours, ref)
    assert rel < max_rel_l2, f"relative L2 {rel:.3e} >= {max_rel_l2}"
    assert c > min_corr, f"correlation {c:.7f} <= {min_corr}"
    np.testing.assert_allclose(ours, ref, atol=1e-3 * float(ref.max()))
