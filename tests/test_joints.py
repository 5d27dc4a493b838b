"""Grood & Suntay joint coordinates against closed forms, scipy's Cardan angles and
the mirror symmetry of left and right knees."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kneereg.joints import MIRROR, joint_angles


def _rt(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def _tibia_in_femur(flex: float, valgus: float, ext: float, q: np.ndarray) -> np.ndarray:
    """The right knee's tibia frame in the femur's: Rx(-flex) Ry(-valgus) Rz(-ext),
    origin at q1 e1 + q2 e2 - q3 e3 of the resulting joint axes."""
    r = Rotation.from_euler("XYZ", [-flex, -valgus, -ext], degrees=True).as_matrix()
    e1 = np.array([1.0, 0, 0])
    e3 = r[:, 2]
    e2 = np.cross(e3, e1)
    e2 /= np.linalg.norm(e2)
    return _rt(r, q[0] * e1 + q[1] * e2 - q[2] * e3)


@pytest.mark.parametrize("side", ["right", "left"])
def test_known_relative_poses_decompose_exactly(side: str) -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        flex, valgus, ext = rng.uniform(-10, 120), rng.uniform(-15, 15), rng.uniform(-30, 30)
        q = rng.uniform(-20, 20, 3)
        rel = _tibia_in_femur(flex, valgus, ext, q)
        if side == "left":
            rel = MIRROR @ rel @ MIRROR  # the same motion, physically mirrored
        femur = _rt(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.uniform(-500, 500, 3))  # any world frame
        a = joint_angles(femur, femur @ rel, side)
        assert a.flexion_deg == pytest.approx(flex, abs=1e-7)
        assert a.valgus_deg == pytest.approx(valgus, abs=1e-7)
        assert a.external_rotation_deg == pytest.approx(ext, abs=1e-7)
        np.testing.assert_allclose([a.lateral_mm, a.anterior_mm, a.distraction_mm], q, atol=1e-7)


def test_agrees_with_scipy_cardan_angles_and_physical_signs() -> None:
    # independent: scipy's intrinsic XYZ angles of the relative rotation are (-flex, -valgus, -ext)
    rng = np.random.default_rng(1)
    for _ in range(20):
        r = Rotation.from_euler("XYZ", rng.uniform([-100, -15, -30], [10, 15, 30]), degrees=True)
        a = joint_angles(np.eye(4), _rt(r.as_matrix(), np.zeros(3)), "right")
        np.testing.assert_allclose(-r.as_euler("XYZ", degrees=True), [a.flexion_deg, a.valgus_deg, a.external_rotation_deg], atol=1e-7)
    # physical meaning, right knee (x lateral, y anterior, z superior): a bent knee's
    # tibial axis (ankle -> knee) points anterior; a valgus knee's ankle moves lateral
    bent = Rotation.from_rotvec([-np.pi / 2, 0, 0]).as_matrix()
    assert bent[:, 2] @ [0, 1, 0] == pytest.approx(1.0)
    assert joint_angles(np.eye(4), _rt(bent, np.zeros(3)), "right").flexion_deg == pytest.approx(90.0)
    valgus = Rotation.from_rotvec([0, np.radians(-8), 0]).as_matrix()  # the tibial axis leans medial (-x) toward the knee
    assert valgus[:, 2][0] < 0
    assert joint_angles(np.eye(4), _rt(valgus, np.zeros(3)), "right").valgus_deg == pytest.approx(8.0)
    out = Rotation.from_rotvec([0, 0, np.radians(-10)]).as_matrix()  # anterior axis turned lateral (+x)
    assert out[:, 1][0] > 0
    assert joint_angles(np.eye(4), _rt(out, np.zeros(3)), "right").external_rotation_deg == pytest.approx(10.0)


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="side"):
        joint_angles(np.eye(4), np.eye(4), "both")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="distal_to_world"):
        joint_angles(np.eye(4), np.diag([1.0, 1.0, -1.0, 1.0]), "right")
    with pytest.raises(ValueError, match="undefined"):
        joint_angles(np.eye(4), _rt(Rotation.from_rotvec([0, np.pi / 2, 0]).as_matrix(), np.zeros(3)), "right")
