"""Anatomical frames, the knee's side, and posture changes that add known flexion."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kneereg.anatomy import anatomical_frames, knee_side, read_landmarks
from kneereg.data.bone import BONES
from kneereg.io.ct import CT
from kneereg.joints import joint_angles
from kneereg.phantom import make_knee
from kneereg.phantom.articulate import bone_volumes, flex, render_posture


@pytest.fixture(scope="module")
def knee_ct() -> CT:
    k = make_knee(3, spacing=2.0, soft_tissue=False)
    aff = np.diag([*k.spacing, 1.0])
    aff[:3, 3] = k.origin
    return CT(hu=k.hu, affine=aff, labels=k.labels, source="knee3"), k


def _mirror(ct: CT) -> CT:
    """The same knee as the other side: array axis 0 reversed, world x negated."""
    aff = ct.affine.copy()
    aff[0, 3] = -(ct.affine[0, 3] + (ct.hu.shape[0] - 1) * ct.affine[0, 0])
    return CT(hu=ct.hu[::-1].copy(), affine=aff, labels=ct.labels[::-1].copy(), source="mirrored")


def test_frames_are_rigid_and_follow_the_anatomy(knee_ct) -> None:
    ct, k = knee_ct
    side = knee_side(ct.labels, ct.affine, BONES)
    assert side == k.params.side
    frames = anatomical_frames(ct.labels, ct.affine, BONES, side)
    assert set(frames) == {"femur", "tibia", "patella"}
    for name, f in frames.items():
        r = f[:3, :3]
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
        assert r[2, 2] > 0.8 and r[0, 0] > 0.8, name  # z superior, x the patient's right
    # the femur's origin lies above the tibia's, and both near the joint line
    assert frames["femur"][2, 3] > frames["tibia"][2, 3]
    assert np.linalg.norm(frames["femur"][:3, 3] - frames["tibia"][:3, 3]) < 60


def test_landmarks_set_the_medio_lateral_axis_and_origin(knee_ct, tmp_path) -> None:
    ct, k = knee_ct
    lm = {name: np.asarray(v, float) for name, v in k.landmarks.items()}  # bone frame = world here
    path = tmp_path / "lm.json"
    path.write_text(json.dumps({"landmarks": {n: v.tolist() for n, v in lm.items()}}))
    got = read_landmarks(path)
    side = knee_side(ct.labels, ct.affine, BONES, got)
    assert side == k.params.side
    f = anatomical_frames(ct.labels, ct.affine, BONES, side, got)["femur"]
    assert np.allclose(f[:3, 3], (lm["medial_epicondyle"] + lm["lateral_epicondyle"]) / 2)
    epi = lm["lateral_epicondyle"] - lm["medial_epicondyle"]
    epi = epi - (epi @ f[:3, 2]) * f[:3, 2]
    sign = 1.0 if side == "right" else -1.0
    assert np.allclose(f[:3, 0], sign * epi / np.linalg.norm(epi))
    path.write_text(json.dumps({"landmarks": {"x": [1, 2]}}))
    with pytest.raises(ValueError, match="three finite numbers"):
        read_landmarks(path)


def test_side_of_a_mirrored_knee_flips(knee_ct) -> None:
    ct, k = knee_ct
    m = _mirror(ct)
    assert knee_side(m.labels, m.affine, BONES) != knee_side(ct.labels, ct.affine, BONES)


@pytest.mark.parametrize("mirrored", [False, True])
def test_flex_adds_exactly_its_angle_on_either_side(knee_ct, mirrored: bool) -> None:
    ct, _ = knee_ct
    ct = _mirror(ct) if mirrored else ct
    side = knee_side(ct.labels, ct.affine, BONES)
    fr = anatomical_frames(ct.labels, ct.affine, BONES, side)
    a0 = joint_angles(fr["femur"], fr["tibia"], side)
    for deg in (10.0, 45.0):
        a = joint_angles(fr["femur"], flex(fr["femur"], deg) @ fr["tibia"], side)
        assert a.flexion_deg - a0.flexion_deg == pytest.approx(deg, abs=1e-9)
        assert a.valgus_deg == pytest.approx(a0.valgus_deg, abs=1e-9)
        assert a.external_rotation_deg == pytest.approx(a0.external_rotation_deg, abs=1e-9)


def test_a_posture_render_at_the_ct_posture_is_the_whole_ct(knee_ct, projector) -> None:
    from kneereg.drr import render_drr
    from kneereg.geometry import Pose

    ct, _ = knee_ct
    vols = bone_volumes(ct, BONES)
    cam = Pose.canonical_view(0.0, 700.0).matrix
    shift = np.eye(4)
    shift[:3, 3] = -ct.volume().centre
    cam = cam @ shift
    parts = render_posture(ct, vols, {b: cam for b in ("femur", "tibia", "fibula", "patella")}, projector)
    whole = render_drr(ct.volume(), Pose.from_matrix(cam @ ct.bone_to_world), projector)
    # tissue + each bone's contrast over water = the CT (bone marrow below water aside)
    assert np.abs(parts - whole).max() < 3e-3 * whole.max()
    assert np.abs(parts - whole).mean() < 1e-4 * whole.max()


@pytest.mark.parametrize("held", ["femur", "tibia", "patella"])
def test_flexion_moves_hold_one_bone_and_flex_the_knee(knee_ct, held: str) -> None:
    """Whichever bone is held, it does not move, and the tibia's flexion relative to the
    femur grows by exactly the angle (the patella's by two thirds of it)."""
    from kneereg.phantom.articulate import PATELLA_RATIO, flexion_moves

    ct, _ = knee_ct
    side = knee_side(ct.labels, ct.affine, BONES)
    fr = anatomical_frames(ct.labels, ct.affine, BONES, side)
    m = flexion_moves(fr["femur"], 30.0, held=held)
    assert np.allclose(m[held], np.eye(4), atol=1e-12)
    rel = np.linalg.inv(m["femur"]) @ m["tibia"]  # the tibia's move in the femur's frame
    assert np.allclose(rel, flex(fr["femur"], 30.0), atol=1e-9)
    assert np.allclose(np.linalg.inv(m["femur"]) @ m["patella"], flex(fr["femur"], PATELLA_RATIO * 30.0), atol=1e-9)
    with pytest.raises(ValueError, match="held"):
        flexion_moves(fr["femur"], 10.0, held="skull")


def test_the_femur_frame_of_a_grid_is_the_worlds_and_needs_no_fibula(knee_ct) -> None:
    """``femur_frame_of`` on the CT's grid (origin + ijk * spacing; the world of an
    axis-aligned CT) is ``anatomical_frames``' femur, mapped by ``to``; a label map
    without the fibula still gives it (no side is needed), one without the femur gives
    None, and a centred grid (origin None) is the one ``prepare_bone`` uses."""
    from kneereg.anatomy import femur_frame_of

    ct, k = knee_ct
    want = anatomical_frames(ct.labels, ct.affine, BONES, knee_side(ct.labels, ct.affine, BONES))["femur"]
    got = femur_frame_of(ct.labels, k.spacing, k.origin)
    assert got is not None and np.allclose(got, want, atol=1e-9)
    shift = np.eye(4)
    shift[:3, 3] = [5.0, -7.0, 2.0]
    assert np.allclose(femur_frame_of(ct.labels, k.spacing, k.origin, to=shift), shift @ want, atol=1e-9)
    no_fibula = np.where(ct.labels == BONES["fibula"], 0, ct.labels)
    assert np.allclose(femur_frame_of(no_fibula, k.spacing, k.origin), want, atol=1e-9)
    assert femur_frame_of(np.where(ct.labels == BONES["femur"], 0, ct.labels), k.spacing, k.origin) is None
    centre = -(np.asarray(ct.labels.shape) - 1) / 2 * np.asarray(k.spacing)
    moved = femur_frame_of(ct.labels, k.spacing, None)
    assert moved is not None and np.allclose(moved[:3, :3], want[:3, :3]) and np.allclose(moved[:3, 3], want[:3, 3] - np.asarray(k.origin) + centre)


def test_a_flexing_sequence_flexes_and_turns_by_its_schedule(knee_ct) -> None:
    """``flexing_sequence``: frame i's tibia is flexed ``flexion_deg[i]`` relative to the
    femur (the joint angles read it back), the patella by two thirds of it, the femur
    turned by its share of ``orbit_deg``; the cameras are the truth's."""
    from kneereg.geometry import Projector
    from kneereg.phantom.articulate import flexing_sequence

    ct, _ = knee_ct
    proj = Projector(shape=(48, 48), pixel_spacing=(4.0, 4.0))
    sim = flexing_sequence(ct, frames=4, views=2, max_flexion=60.0, orbit_deg=30.0, projector=proj)
    np.testing.assert_allclose(sim.flexion_deg, [0, 20, 40, 60])
    assert len(sim.images) == 4 and all(len(v) == 2 and v[0].shape == (48, 48) for v in sim.images)
    side = knee_side(ct.labels, ct.affine, BONES)
    frames = anatomical_frames(ct.labels, ct.affine, BONES, side)
    for i, d in enumerate(sim.flexion_deg):
        m = sim.moves[i]
        turn = np.degrees(np.arccos(np.clip((np.trace(m["femur"][:3, :3]) - 1) / 2, -1, 1)))
        assert turn == pytest.approx(10.0 * i, abs=1e-6)
        rel_t = np.linalg.inv(m["femur"]) @ m["tibia"]
        rel_p = np.linalg.inv(m["femur"]) @ m["patella"]
        a0, a = joint_angles(frames["femur"], frames["tibia"], side), joint_angles(frames["femur"], rel_t @ frames["tibia"], side)
        assert a.flexion_deg - a0.flexion_deg == pytest.approx(d, abs=1e-6)
        assert a.valgus_deg == pytest.approx(a0.valgus_deg, abs=1e-6)
        ang_p = np.degrees(np.arccos(np.clip((np.trace(rel_p[:3, :3]) - 1) / 2, -1, 1)))
        assert ang_p == pytest.approx(2 / 3 * d, abs=1e-6)
        np.testing.assert_allclose(sim.truth(i, "tibia", 1), sim.cameras[1] @ m["tibia"])
    with pytest.raises(ValueError, match="views"):
        flexing_sequence(ct, frames=2, views=3, projector=proj)
