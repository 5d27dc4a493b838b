"""The knee-level registration: joint angles of bones at known poses, the JSON and CSV
it writes, and one real (global-only) run over every shipped bone."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from kneereg.anatomy import anatomical_frames, knee_side
from kneereg.cli import main
from kneereg.data.bone import BONES
from kneereg.geometry import Pose
from kneereg.io.ct import CT
from kneereg.knee import CSV_FIELDS, BoneResult, KneeOptions, KneeRegistrar, KneeRegistration, csv_row, knee_document, knee_joints
from kneereg.phantom import make_knee
from kneereg.phantom.articulate import flex
from kneereg.register import Registration, _ASSETS


def _ok(pose: np.ndarray) -> Registration:
    return Registration(True, "ok", Pose.from_matrix(pose), Pose.from_matrix(pose), None, None, None, [], [], {}, p_success=0.99)


@pytest.fixture(scope="module")
def knee_ct() -> tuple[CT, object]:
    k = make_knee(4, spacing=2.0)
    aff = np.diag([*k.spacing, 1.0])
    aff[:3, 3] = k.origin
    return CT(hu=k.hu, affine=aff, labels=k.labels, source="knee4"), k


def test_joint_angles_of_bones_placed_at_known_poses(knee_ct) -> None:
    ct, _ = knee_ct
    side = knee_side(ct.labels, ct.affine, BONES)
    fr = anatomical_frames(ct.labels, ct.affine, BONES, side)
    cam = Pose.from_axis_angle([0.2, -0.4, 0.1], [5.0, -8.0, 700.0]).matrix
    base, _ = knee_joints({b: BoneResult(_ok(cam), cam) for b in ("femur", "tibia", "patella")}, fr, side)
    moved = {"femur": cam, "tibia": cam @ flex(fr["femur"], 35.0), "patella": cam @ flex(fr["femur"], 20.0)}
    bones = {b: BoneResult(_ok(m), m) for b, m in moved.items()}
    joints, reasons = knee_joints(bones, fr, side)
    assert not reasons
    assert joints["tibiofemoral"].flexion_deg - base["tibiofemoral"].flexion_deg == pytest.approx(35.0, abs=1e-6)
    assert joints["patellofemoral"].flexion_deg - base["patellofemoral"].flexion_deg == pytest.approx(20.0, abs=1e-6)
    assert joints["tibiofemoral"].valgus_deg == pytest.approx(base["tibiofemoral"].valgus_deg, abs=1e-6)
    # an unverified bone: no angles, and a reason naming it
    bones["tibia"].registration.success = False
    joints, reasons = knee_joints(bones, fr, side)
    assert joints["tibiofemoral"] is None and "tibia" in reasons["tibiofemoral"]

    knee = KneeRegistration(bones, joints, side, fr, "automatic", {"total_ms": 12.0}, reasons)
    doc = knee_document(knee, ct, {})
    json.dumps(doc, allow_nan=False)
    assert "matrix" in doc["bones"]["femur"] and "unverified_matrix" in doc["bones"]["tibia"]
    assert doc["joints"]["tibiofemoral"] is None and doc["joints"]["patellofemoral"]["flexion_deg"] == pytest.approx(joints["patellofemoral"].flexion_deg)
    row = csv_row(knee, ["a.png"])
    assert list(row) == list(CSV_FIELDS) and row["tibia_success"] == 0 and row["tibiofemoral_flexion_deg"] == ""


def test_unknown_bone_and_missing_labels_are_clear_errors(knee_ct) -> None:
    ct, _ = knee_ct
    reg = KneeRegistrar(options=KneeOptions(bones=("femur", "hip")), refine=False)
    with pytest.raises(ValueError, match="hip"):
        reg.register(ct, [np.zeros((8, 8))], [None])
    with pytest.raises(ValueError, match="label map"):
        KneeRegistrar().register(CT(hu=ct.hu, affine=ct.affine), [np.zeros((8, 8))], [None])
    only = KneeRegistrar(options=KneeOptions(bones=("femur",)), refine=False)
    with pytest.raises(ValueError, match=r"known\['hip'\]"):
        only.register(ct, [np.zeros((8, 8))], [None], known={"hip": np.eye(4)})
    with pytest.raises(ValueError, match="rotation"):
        only.register(ct, [np.zeros((8, 8))], [None], known={"femur": np.diag([2.0, 1.0, 1.0, 1.0])})
    for bad in ({"hip": 1.5}, {"patella": -1.0}, {"patella": "1.5"}):
        with pytest.raises(ValueError, match="joint_pass_restarts_deg"):
            KneeOptions(joint_pass_restarts_deg=bad)


def test_a_known_bone_is_given_not_registered(knee_ct) -> None:
    """``known``: the bone is reported at the given pose, verified as given, and nothing
    is registered for it."""
    ct, _ = knee_ct
    cam = Pose.from_axis_angle([0.1, 0.2, -0.3], [4.0, -6.0, 700.0]).matrix
    res = KneeRegistrar(options=KneeOptions(bones=("femur",)), refine=False).register(ct, [np.zeros((8, 8))], [None], known={"femur": cam})
    femur = res.bones["femur"]
    assert femur.success and femur.registration.reason.startswith("given")
    np.testing.assert_allclose(femur.world_to_camera, cam)
    np.testing.assert_allclose(femur.registration.pose_ct.matrix, cam @ ct.bone_to_world, atol=1e-9)
    assert "femur_ms" not in res.timings_ms


def test_register_all_bones_from_the_command_line(knee_ct, tmp_path, capsys) -> None:
    """Every shipped bone is registered, the fibula follows the
    tibia when a tibia model ships, the JSON and the CSV row are written, and each
    bone's start and verdict are reported on stderr as it goes."""
    import nibabel as nib

    from kneereg.capture import realistic_radiograph
    from kneereg.geometry import Projector
    from kneereg.io.ct import hu_to_mu
    from kneereg.io.images import write_image
    from kneereg.volume import Volume

    ct, k = knee_ct
    aff = ct.affine
    nib.save(nib.Nifti1Image(np.round(ct.hu).astype(np.int16), aff), str(tmp_path / "ct.nii.gz"))
    nib.save(nib.Nifti1Image(ct.labels, aff), str(tmp_path / "labels.nii.gz"))
    proj = Projector()
    cam = Pose.canonical_view(10.0, 700.0).matrix
    shift = np.eye(4)
    shift[:3, 3] = -np.argwhere(ct.labels == 1).mean(0) * ct.spacing - ct.origin
    img = realistic_radiograph(Volume(hu_to_mu(ct.hu), ct.spacing, ct.origin), Pose.from_matrix(cam @ shift), proj, np.random.default_rng(0))
    write_image(tmp_path / "xr.png", img, proj.pixel_spacing, bits=16)
    argv = ["register", "--ct", str(tmp_path / "ct.nii.gz"), "--labels", str(tmp_path / "labels.nii.gz"), "--bone", "all",
            "--xray", str(tmp_path / "xr.png"), "--pixel-spacing", "1.6", "--out", str(tmp_path / "knee.json"), "--csv", str(tmp_path / "knee.csv"),
            "--overlay", str(tmp_path / "knee.png"), "--hypotheses", "1", "--spin-deg"]
    assert main(argv) == 0  # no --refine: global solves only, which keeps the test fast
    doc = json.loads((tmp_path / "knee.json").read_text())
    shipped = {p.stem for p in _ASSETS.glob("*.pt")}
    expect = {b for b in ("femur", "tibia", "patella") if b in shipped} | ({"fibula"} if "tibia" in shipped else set())
    assert set(doc["bones"]) == expect
    assert doc["side"] == k.params.side
    for b, e in doc["bones"].items():
        m = np.asarray(e.get("matrix", e.get("unverified_matrix")))
        assert m.shape == (4, 4), b
    rows = list(csv.DictReader((tmp_path / "knee.csv").open()))
    assert len(rows) == 1 and rows[0]["side"] == k.params.side
    err = capsys.readouterr().err
    registered = [b for b in doc["bones"] if b != "fibula" or "tibia" not in doc["bones"]]
    for i, b in enumerate(registered):
        assert f"[{i + 1}/{len(registered)}] {b}: registering" in err
        assert f"[{i + 1}/{len(registered)}] {b}: {'verified' if doc['bones'][b]['success'] else 'not verified'}" in err
    assert (tmp_path / "knee.png").stat().st_size > 0


def _flexed_case(ct: CT, bone: str, deg: float, **options):
    """A registrar of ``bone`` (refined, one hypothesis, ``options`` laid over), its prepared CT, and a
    radiograph (line integrals) of the knee flexed ``deg`` away from the CT with ``bone``
    at a training pose ``truth``; also the femur's true pose (CT -> camera) there."""
    from kneereg.geometry import Projector, sample_training_pose
    from kneereg.phantom.articulate import FlexedKnee, flexion_moves
    from kneereg.register import Registrar, default_model_path

    reg = Registrar(default_model_path(bone), **{"refine": True, "display_gamma": None, "hypotheses": 1, "spin_deg": (), "view_hypotheses": False, **options})
    prep = reg.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, bone)
    proj = Projector()
    truth = sample_training_pose(np.random.default_rng(5))
    to_world = ct.bone_to_world @ prep.bone.bone_to_ct()
    knee = FlexedKnee(ct, bone, to_world)
    cam = truth.matrix @ np.linalg.inv(to_world)  # CT world -> camera at the CT's posture
    femur = Pose.from_matrix(cam @ flexion_moves(knee.femur_frame, deg, held=bone)["femur"] @ ct.bone_to_world)
    return reg, prep, proj, truth, knee.lines(truth, deg, proj), femur, cam, knee


def test_a_bone_registered_before_is_rendered_where_it_was_placed(knee_ct) -> None:
    """``Registrar.register(placed=)``: the femur group of the tibia's CT is rendered at
    the given femur pose (exactly the femur's DRR there), it is not placed again, and a
    femur placed at its true pose in a radiograph flexed 30 deg away from the CT brings
    the tibia home from a start 5 mm off and explains the image better than the femur
    left at the CT's posture."""
    from kneereg.drr import render_drr
    from kneereg.metrics import pose_errors

    ct, _ = knee_ct
    reg, prep, proj, truth, image, femur, cam, knee = _flexed_case(ct, "tibia", 30.0)
    known, rest = reg._known_others(prep, {"femur": femur})
    assert [n for n, _ in rest] == ["patella"] and len(known) == 1
    a, b = render_drr(known[0][0], known[0][1], proj), render_drr(knee.volumes["femur"], femur, proj)
    assert b.max() > 0 and np.abs(a - b).sum() <= 1e-4 * np.abs(b).sum()
    with pytest.raises(TypeError, match="placed"):
        reg._known_others(prep, {"femur": femur.matrix})
    near = Pose(truth.R, truth.t + np.array([2.0, -1.5, 4.0]))
    outs = [reg.register([image], [proj], prep, starts=[near], placed={"femur": placed})
            for placed in (femur, Pose.from_matrix(cam @ ct.bone_to_world))]  # the femur at the truth; at the CT's posture
    assert all("femur" not in out.refinement.get("other_bones", {}) for out in outs)
    assert pose_errors(prep.points, outs[0].pose, truth).mtre < 3.0
    assert outs[0].refinement["similarity_after"] > outs[1].refinement["similarity_after"] + 0.1


def test_the_patellas_soft_tissue_can_move_with_the_femur(knee_ct) -> None:
    """``tissue_with``: in a radiograph of the knee flexed 40 deg away from the CT (the
    soft tissue with the femur), the patella's DRR at its true pose explains the image
    far better with its tissue context held at the femur's pose than turning with the
    patella; the refinement stays at the truth; a carrier not placed is a clear error."""
    from kneereg.metrics import pose_errors

    ct, _ = knee_ct
    reg, prep, proj, truth, image, femur, _, _ = _flexed_case(ct, "patella", 40.0)
    known, _ = reg._known_others(prep, {"femur": femur})
    sims = {}
    for carrier in (femur, None):
        vols, fixed = reg._tissue_moved(prep, known, carrier)
        assert (vols[1] is None) == (carrier is not None) and len(fixed) == len(known) + (carrier is not None)
        at = Registration(True, "truth", truth, None, None, None, None, [], [], {})
        reg._refine(at, [image], [proj], vols, [np.eye(4)], fixed=fixed)
        sims[carrier is not None] = at.refinement["similarity_before"]
        if carrier is not None:
            assert pose_errors(prep.points, at.pose, truth).mtre < 0.5
    assert sims[True] > 0.8 and sims[True] > sims[False] + 0.3
    with pytest.raises(ValueError, match="tissue_with"):
        reg.register([image], [proj], prep, placed={"femur": femur}, tissue_with="tibia")


def test_knee_calibrations_ship_for_the_bones_registered_beside_the_femur() -> None:
    """The tibia's and patella's knee calibrations load, were fitted for the shipped
    models, and a registrar with ``verification=None`` uses none."""
    from kneereg.register import Registrar, default_model_path

    for bone in ("tibia", "patella"):
        reg = Registrar(default_model_path(bone))
        assert reg.placed_calibration is not None and reg.placed_calibration.meta["model_id"] == reg.model_id
        assert reg.placed_calibration.meta["path"].startswith("knee")
        assert Registrar(default_model_path(bone), verification=None).placed_calibration is None
    assert Registrar(default_model_path("femur")).placed_calibration is None  # the femur is registered first, on its own


def test_the_joint_pass_verifies_with_the_knee_calibration(knee_ct) -> None:
    """The joint pass refines a bone beside the verified others, so it re-verifies with
    the bone's knee calibration, whether the bone was registered beside the placed femur
    or on its own (the femur verified only later): the p_success it writes is the knee
    calibration's from the same features, and the single-bone calibration scores them
    otherwise (so the choice shows)."""
    import copy

    from kneereg.verify import FEATURES

    ct, _ = knee_ct
    reg, prep, proj, truth, image, femur, _, _ = _flexed_case(ct, "tibia", 30.0)
    assert reg.placed_calibration is not None and reg.calibration is not None
    near = Pose(truth.R, truth.t + np.array([2.0, -1.5, 4.0]))
    knee = KneeRegistrar()
    knee._registrars["tibia"] = reg
    for placed in ({"femur": femur}, {}):
        mine = copy.deepcopy(reg.register([image], [proj], prep, starts=[near], placed=placed))
        assert mine.p_success is not None
        results = {"femur": BoneResult(_ok(femur.matrix), femur.matrix), "tibia": BoneResult(mine, mine.pose_world(ct.bone_to_world))}
        knee._joint_pass("tibia", results, {"tibia": prep}, [image], [proj], [np.eye(4)])
        assert "joint_pass" in mine.refinement
        x = np.array([mine.verification[f] for f in FEATURES])
        assert mine.p_success == pytest.approx(reg.placed_calibration.p_success(x), abs=1e-12)
        assert abs(mine.p_success - float(reg.calibration.p_success(x))) > 1e-3


def test_the_femurs_last_pass_places_the_others_from_flexion_starts(knee_ct, tmp_path) -> None:
    """``ScheduleOptions.others_flexion_deg``: the other groups' starts relative to the
    femur are the CT's posture flexed about the femur's axis (closed form: the group
    moves in CT world as ``flex`` moves it; the patella by ``PATELLA_RATIO``), and in a
    radiograph flexed 50 deg away from the CT the femur's last pass places the tibia +
    fibula near their flexion and explains the image better than from the posture
    alone. A calibration fitted without the starts does not vouch for them."""
    from kneereg.anatomy import PATELLA_RATIO
    from kneereg.options import ScheduleOptions

    from kneereg.verify import CALIBRATION_DIR

    ct, _ = knee_ct
    doc = json.loads((CALIBRATION_DIR / "femur.json").read_text())
    doc["meta"].pop("others_flexion_deg", None)  # rows registered with the others started at the posture
    posture_rows = tmp_path / "femur.json"
    posture_rows.write_text(json.dumps(doc))
    reg, prep, proj, truth, image, *_ = _flexed_case(ct, "femur", 50.0, others_flexion_deg=(0.0, 25.0, 50.0), verification=posture_rows)
    plain = _flexed_case(ct, "femur", 50.0, verification=posture_rows)[0]
    frames = anatomical_frames(ct.labels, ct.affine, BONES, knee_side(ct.labels, ct.affine, BONES))
    starts = reg._others_flexion(prep, prep.others)
    assert starts is not None and set(starts) == {n for n, _ in prep.others}
    assert reg._others_flexion(prep, []) is None
    to_world = ct.bone_to_world @ prep.bone.bone_to_ct()
    x = np.array([10.0, -20.0, 30.0, 1.0])
    for name, m in starts.items():
        share = PATELLA_RATIO if "patella" in name else 1.0
        assert m.shape == (3, 4, 4) and np.allclose(m[0], np.eye(4))
        assert np.allclose(to_world @ m[2] @ x, flex(frames["femur"], share * 50.0) @ to_world @ x)
    outs = [r.register([image], [proj], prep, starts=[truth]) for r in (plain, reg)]
    assert [o.refinement["others_start"] for o in outs] == ["posture", "flexion"]
    assert outs[1].refinement["others_flexion_deg"] == [0.0, 25.0, 50.0]
    turned = [Pose.from_matrix(np.asarray(o.refinement["other_bones"]["tibia+fibula"]["pose_from_posture"])).rotation_error_deg(Pose.from_matrix(np.eye(4)))
              for o in outs]
    assert abs(turned[1] - 50.0) < 5.0 and abs(turned[0] - 50.0) > abs(turned[1] - 50.0), turned
    sims = [o.refinement["linearized"]["similarity_after"] if o.refinement["linearized"]["applied"] else o.refinement["linearized"]["similarity_before"] for o in outs]
    assert sims[1] > sims[0], sims
    assert len(outs[1].refinement["other_bones"]["tibia+fibula"]["start_similarities"]) == 3
    assert "start_similarities" not in outs[0].refinement["other_bones"]["tibia+fibula"]
    # a calibration whose rows started the others at the posture refuses these
    assert reg.calibration is not None and plain.schedule_options.others_flexion_deg == ()
    assert not outs[1].success and "others_flexion_deg" in outs[1].reason
    assert "others_flexion_deg" not in outs[0].reason
    with pytest.raises(ValueError, match="others_flexion_deg"):
        ScheduleOptions(others_flexion_deg=(0.0, float("nan")))
