"""kneereg's DRR and projection geometry against DiffDRR 0.6.1 (the field's reference).

Both sides run an exact Siddon path (DiffDRR: sorted plane crossings, nearest-voxel
lookup at segment midpoints, weights = chord length in mm), so on the *same* grid the
images agree to float32 rounding, not to a discretisation error: the tolerance is
``relative L2 < 1e-4`` and ``correlation > 0.99999`` (measured ~4e-6 relative L2). No
scale factor is applied -- the density handed to DiffDRR is the attenuation itself and
both integrate attenuation x mm. The volume is random per voxel (a half-voxel shift or a
transposed axis changes every pixel) with an off-centre dense block (a flip moves it),
on an anisotropic, non-cubic grid with an off-centre origin; poses are oblique.
"""

import numpy as np
import pytest

pytest.importorskip("diffdrr", reason="DiffDRR comparison needs the dev extra (pip install 'kneereg[dev]')")
torch = pytest.importorskip("torch")

import kneereg  # noqa: E402
from conftest import AGREEMENT_PROJECTORS, OBLIQUE, agreement_volume, assert_images_agree, rel_l2  # noqa: E402
from kneereg.baselines.diffdrr import pose_from_diffdrr, render, to_diffdrr  # noqa: E402

REL_L2 = 1e-4  # float32 rounding of two exact Siddon implementations
CORR = 0.99999


def _volume() -> kneereg.Volume:
    return agreement_volume(zero_border=False)


def _assert_agree(ours: np.ndarray, ref: np.ndarray) -> None:
    assert_images_agree(ours, ref, REL_L2, CORR)


@pytest.mark.parametrize("projector", list(AGREEMENT_PROJECTORS.values()), ids=list(AGREEMENT_PROJECTORS))
def test_siddon_matches_diffdrr(projector):
    vol = _volume()
    ours = kneereg.render_drr(vol, OBLIQUE, projector, method="siddon")
    drr, pose_rt = to_diffdrr(vol, OBLIQUE, projector, renderer="siddon")
    ref = render(drr, pose_rt)[0]  # (H, W)
    _assert_agree(ours, ref)

    # the comparison can fail: the mirrored volume (axis 0) gives a clearly different image
    mirrored = kneereg.Volume(vol.data[::-1].copy(), vol.spacing, vol.origin)
    assert rel_l2(kneereg.render_drr(mirrored, OBLIQUE, projector), ref) > 0.05


def test_batch_of_canonical_and_sampled_views_matches_diffdrr():
    vol = _volume()
    projector = kneereg.Projector(shape=(40, 56), principal_point=(30.0, 17.0))
    rng = np.random.default_rng(3)
    poses = [
        kneereg.Pose.canonical_view(0.0, 700.0),  # AP
        kneereg.Pose.canonical_view(90.0, 700.0),  # lateral
        kneereg.sample_training_pose(rng, sod=700.0),
    ]
    ours = kneereg.render_drr(vol, poses, projector)  # (B, H, W)
    drr, pose_rt = to_diffdrr(vol, poses, projector)
    ref = render(drr, pose_rt)  # (B, H, W)
    for b in range(len(poses)):
        _assert_agree(ours[b], ref[b])


def test_point_projection_matches_diffdrr():
    # DiffDRR's perspective_projection puts pixel centres at half-integers (corner origin)
    projector = kneereg.Projector(sdd=1000.0, pixel_spacing=(1.6, 1.3), shape=(48, 72), principal_point=(22.0, 31.5))
    vol = _volume()
    drr, pose_rt = to_diffdrr(vol, OBLIQUE, projector)
    pts = np.random.default_rng(1).uniform(-25, 25, size=(50, 3))  # (N, 3) bone frame, mm
    uv, depth, _ = kneereg.project_points(pts, OBLIQUE, projector)
    theirs = drr.perspective_projection(pose_rt, torch.as_tensor(pts[None], dtype=torch.float32))[0].numpy()
    np.testing.assert_allclose(uv, theirs - 0.5, atol=1e-3)
    np.testing.assert_allclose(depth, OBLIQUE.apply(pts)[:, 2], rtol=1e-6)  # points go to the core as float32


def test_pose_round_trip():
    poses = [OBLIQUE, kneereg.Pose.canonical_view(37.0, 720.0)]
    from kneereg.baselines.diffdrr import pose_to_diffdrr

    back = pose_from_diffdrr(pose_to_diffdrr(poses, dtype=torch.float64))
    for p, q in zip(poses, back):
        np.testing.assert_allclose(q.matrix, p.matrix, atol=1e-9)
