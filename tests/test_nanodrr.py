"""kneereg's trilinear DRR and geometry against nanodrr 0.1.7 (DiffDRR's faster reimplementation).

Both sides integrate the same trilinear interpolant by the midpoint rule (nanodrr:
``n_samples`` equal parts of each clipped ray; kneereg: parts of at most ``step`` mm), so
as both refine they converge to the same line integral. Measured on the volume below:
nanodrr at 4096 samples/ray vs kneereg at step 0.05 mm agree to 1.2e-5 relative L2 (the
float32 floor); at the settings used here (nanodrr 1024 samples/ray, ~0.06 mm apart on
these ~60 mm chords; kneereg step 0.1 mm) 3.4e-5. The tolerance is ``relative L2 < 2e-4``
(~6x margin) and ``correlation > 0.99999``; a mirrored axis, a transposed array or a
pose flipped about the optical axis gives > 5e-2. No scale factor is applied: both
integrate attenuation x mm.

The two interpolants differ only outside the outermost voxel centres (nanodrr: zero
padding, a ramp to 0 over one voxel; kneereg: edge-clamped to the box face), so the
random volume has a one-voxel zero border, where they coincide. It is anisotropic,
non-cubic, with an off-centre origin and an off-centre dense block; poses are oblique.
"""

import numpy as np
import pytest

pytest.importorskip("nanodrr", reason="nanodrr comparison needs the dev extra (pip install 'kneereg[dev]')")
torch = pytest.importorskip("torch")

import kneereg  # noqa: E402
from conftest import AGREEMENT_PROJECTORS, OBLIQUE, agreement_volume, assert_images_agree, rel_l2  # noqa: E402
from kneereg.baselines.nanodrr import pose_from_nanodrr, pose_to_nanodrr, render, to_nanodrr  # noqa: E402

REL_L2 = 2e-4  # measured 3.4e-5 at (1024 samples/ray, step 0.1 mm); converged floor 1.2e-5
CORR = 0.99999
N_SAMPLES = 1024
STEP = 0.1  # mm
SLABS_REL_L2 = 1e-2  # slab march, AP / lateral views, 4 and 8 planes a sample (measured <= 7.3e-3; slices 0.09-0.16)
SLICES_REL_L2 = 1e-2  # one sample per voxel plane (measured 5.9e-3; trilinear at a 1 mm step 3.3e-3): the midpoint rule, not the float floor


def _volume() -> kneereg.Volume:
    return agreement_volume(zero_border=True)


def _assert_agree(ours: np.ndarray, ref: np.ndarray) -> None:
    assert_images_agree(ours, ref, REL_L2, CORR)


@pytest.mark.parametrize("projector", list(AGREEMENT_PROJECTORS.values()), ids=list(AGREEMENT_PROJECTORS))
def test_trilinear_matches_nanodrr(projector):
    vol = _volume()
    ours = kneereg.render_drr(vol, OBLIQUE, projector, method="trilinear", step=STEP)
    subject, drr, rt_inv = to_nanodrr(vol, OBLIQUE, projector)
    ref = render(subject, drr, rt_inv, n_samples=N_SAMPLES)[0]  # (H, W)
    _assert_agree(ours, ref)

    # the comparison can fail: a mirrored axis or a half-turn about the optical axis
    mirrored = kneereg.Volume(vol.data[::-1].copy(), vol.spacing, vol.origin)
    assert rel_l2(kneereg.render_drr(mirrored, OBLIQUE, projector, method="trilinear", step=STEP), ref) > 0.05
    flipped = kneereg.Pose(np.diag([-1.0, -1.0, 1.0]) @ OBLIQUE.R, np.diag([-1.0, -1.0, 1.0]) @ OBLIQUE.t)
    assert rel_l2(kneereg.render_drr(vol, flipped, projector, method="trilinear", step=STEP), ref) > 0.05


@pytest.mark.parametrize("projector", list(AGREEMENT_PROJECTORS.values()), ids=list(AGREEMENT_PROJECTORS))
def test_slices_match_nanodrr(projector):
    """The slice march (one sample per voxel-centre plane of the dominant axis) integrates
    nanodrr's interpolant to the midpoint rule's error at one voxel."""
    vol = _volume()
    subject, drr, rt_inv = to_nanodrr(vol, OBLIQUE, projector)
    ref = render(subject, drr, rt_inv, n_samples=N_SAMPLES)[0]
    ours = kneereg.render_drr(vol, OBLIQUE, projector, method="slices")
    assert rel_l2(ours, ref) < SLICES_REL_L2
    mirrored = kneereg.Volume(vol.data[::-1].copy(), vol.spacing, vol.origin)
    assert rel_l2(kneereg.render_drr(mirrored, OBLIQUE, projector, method="slices"), ref) > 0.05


@pytest.mark.parametrize("view", ["AP", "lateral", "oblique"])
def test_slabs_match_nanodrr_where_slices_drift(view):
    """The slab march (the slice march on the slab stack, pre-averaged over the planes a
    sample stands for) stays near nanodrr's converged image at steps where the plain
    slice march has drifted off: exact for rays along an axis, so the gain is largest
    for the near-axial views of a CT and smaller (error second order in the ray's tilt
    within a slab) for an oblique one."""
    vol = _volume()
    projector = AGREEMENT_PROJECTORS["off-centre"]
    pose = {"AP": kneereg.Pose.canonical_view(0.0, 700.0), "lateral": kneereg.Pose.canonical_view(90.0, 700.0), "oblique": OBLIQUE}[view]
    subject, drr, rt_inv = to_nanodrr(vol, pose, projector)
    ref = render(subject, drr, rt_inv, n_samples=N_SAMPLES)[0]
    h = float(vol.spacing.min())
    err = {(m, k): rel_l2(kneereg.render_drr(vol, pose, projector, method=m, step=k * h), ref) for m in ("slabs", "slices") for k in (1, 4, 8)}
    assert err["slabs", 1] < SLICES_REL_L2
    if view == "oblique":
        assert err["slabs", 4] < err["slices", 4] / 2, err
    else:
        assert max(err["slabs", 4], err["slabs", 8]) < SLABS_REL_L2, err
        assert err["slabs", 8] < err["slices", 8] / 10, err
    mirrored = kneereg.Volume(vol.data[::-1].copy(), vol.spacing, vol.origin)
    assert rel_l2(kneereg.render_drr(mirrored, pose, projector, method="slabs", step=4 * h), ref) > 0.05


def test_batch_of_canonical_and_sampled_views_matches_nanodrr():
    vol = _volume()
    projector = kneereg.Projector(shape=(40, 56), principal_point=(30.0, 17.0))
    rng = np.random.default_rng(3)
    poses = [
        kneereg.Pose.canonical_view(0.0, 700.0),  # AP
        kneereg.Pose.canonical_view(90.0, 700.0),  # lateral
        kneereg.sample_training_pose(rng, sod=700.0),
    ]
    ours = kneereg.render_drr(vol, poses, projector, method="trilinear", step=STEP)  # (B, H, W)
    subject, drr, rt_inv = to_nanodrr(vol, poses, projector)
    ref = render(subject, drr, rt_inv, n_samples=N_SAMPLES)  # (B, H, W)
    for b in range(len(poses)):
        _assert_agree(ours[b], ref[b])


def test_pose_round_trip():
    poses = [OBLIQUE, kneereg.Pose.canonical_view(37.0, 720.0)]
    back = pose_from_nanodrr(pose_to_nanodrr(poses, dtype=torch.float64))
    for p, q in zip(poses, back):
        np.testing.assert_allclose(q.matrix, p.matrix, atol=1e-9)


def test_the_derivative_pass_matches_nanodrrs_autograd_jacobian():
    """kneereg's closed-form DRR derivative (slice march) against nanodrr's forward-mode
    autograd through its trilinear renderer, same motion, on a smooth volume (the two
    interpolants' derivatives differ most on voxel noise). Measured 0.3-1.2% rel. L1."""
    from scipy.ndimage import gaussian_filter

    from kneereg.baselines.nanodrr import pose_jacobian
    from kneereg.drr import render_drr_jacobian

    rng = np.random.default_rng(1)
    d = np.zeros((40, 48, 56), np.float32)
    d[6:34, 6:42, 6:50] = gaussian_filter(rng.random((28, 36, 44)), 2.0) * 0.05
    vol = kneereg.Volume(gaussian_filter(d, 1.0).astype(np.float32), (1.0, 0.9, 1.1), origin=(-20.0, -21.0, -30.0))
    proj = kneereg.Projector(shape=(48, 40), pixel_spacing=(2.0, 2.0), principal_point=(19.5, 23.5))
    pose = kneereg.Pose.canonical_view(17.0)
    centre = [3.0, -2.0, 5.0]
    ours = render_drr_jacobian(vol, pose, proj, centre)
    subject, drr, _ = to_nanodrr(vol, pose, proj)
    ref = pose_jacobian(subject, drr, pose, centre)
    for k in range(6):
        err = np.abs(ours[k] - ref[k]).sum() / np.abs(ref[k]).sum()
        assert err < 0.03, (k, err)
    # it can fail: the motion's rotation taken about another centre
    off = render_drr_jacobian(vol, pose, proj, [30.0, -2.0, 5.0])
    assert np.abs(off[0] - ref[0]).sum() / np.abs(ref[0]).sum() > 0.2
