"""Sequences (kneereg.track): frame lists, tracking from the previous pose, the lost policy."""

import csv
import json

import numpy as np
import pytest

import kneereg
from kneereg.metrics import pose_errors
from kneereg.outcome import Seed
from kneereg.register import Registrar, default_model_path
from kneereg.track import TrackOptions, is_sequence, read_sequence, track


def test_read_sequence_globs_pairs_and_frame_lists(tmp_path):
    for i in (2, 0, 1):
        (tmp_path / f"ap_{i}.png").write_bytes(b"")
        (tmp_path / f"lat_{i}.png").write_bytes(b"")
    ap = str(tmp_path / "ap_*.png")
    assert read_sequence(ap) == [[str(tmp_path / f"ap_{i}.png")] for i in range(3)]  # sorted by name
    pairs = read_sequence([ap, str(tmp_path / "lat_*.png")], views=2)
    assert pairs[1] == [str(tmp_path / "ap_1.png"), str(tmp_path / "lat_1.png")]
    lst = tmp_path / "frames.txt"
    lst.write_text("# two views per frame\nap_0.png, lat_0.png\n\nap_1.png,lat_1.png  # second\n")
    assert read_sequence(str(lst), views=2) == [[str(tmp_path / "ap_0.png"), str(tmp_path / "lat_0.png")], [str(tmp_path / "ap_1.png"), str(tmp_path / "lat_1.png")]]
    assert is_sequence([ap]) and is_sequence([str(lst)]) and not is_sequence([str(tmp_path / "ap_0.png")])
    with pytest.raises(ValueError, match="frames.txt:2: expected 1"):
        read_sequence(str(lst), views=1)
    (tmp_path / "gone.txt").write_text("ap_0.png\nap_9.png\n")
    with pytest.raises(FileNotFoundError, match="gone.txt:2: no such radiograph .*ap_9.png"):
        read_sequence(str(tmp_path / "gone.txt"))
    with pytest.raises(FileNotFoundError, match="no radiograph matches"):
        read_sequence(str(tmp_path / "none_*.png"))
    (tmp_path / "lat_3.png").write_bytes(b"")
    with pytest.raises(ValueError, match=r"different frame counts \[3, 4\]"):
        read_sequence([ap, str(tmp_path / "lat_*.png")], views=2)
    with pytest.raises(ValueError, match="retry_every"):
        TrackOptions(retry_every=0)
    with pytest.raises(ValueError, match="refine_options: unknown"):
        TrackOptions(refine_options={"jacobain": "analytic"})
    with pytest.raises(ValueError, match="set by the registrar"):
        Seed(kneereg.Pose.canonical_view(0.0), refine_options={"volume": None})


@pytest.fixture(scope="module")
def setup():
    from kneereg.phantom import make_knee

    reg = Registrar(default_model_path("femur"), refine_volume="attenuation", hypotheses=1)
    knee = make_knee(900_103)  # outside every training seed range
    ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    return reg, knee, ct


def _moving(truth: kneereg.Pose, n: int, deg: float = 2.0, mm: float = 1.5) -> list[kneereg.Pose]:
    """``truth`` turned ``deg`` more about the camera's x axis and moved ``mm`` per frame."""
    out = []
    for i in range(n):
        step = kneereg.Pose.from_axis_angle([np.deg2rad(deg) * i, 0.0, 0.0], [0.0, 0.0, 0.0])
        R = step.R @ truth.R
        out.append(kneereg.Pose(R, truth.t + np.array([mm * i, 0.0, 0.0])))
    return out


def test_a_seed_refines_only_its_pose(setup):
    reg, _, ct = setup
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(31))
    image = kneereg.render_drr(ct.bone.volume, truth, proj)
    start = kneereg.Pose.from_axis_angle(truth.rotvec + np.array([0.03, -0.02, 0.02]), truth.t + np.array([2.0, -1.5, 4.0]))
    with pytest.raises(ValueError, match="refine=True and no starts"):
        reg.register([image], [proj], ct, refine=False, seed=Seed(start))
    with pytest.raises(ValueError, match="first_level"):
        reg.register([image], [proj], ct, refine=True, seed=Seed(start, first_level=3))
    with pytest.raises(ValueError, match="display_gamma"):
        Seed(start, display_gamma=-1.0)
    out = reg.register([image], [proj], ct, refine=True, seed=Seed(start))
    assert out.hypotheses is None and out.reason.startswith("ok")  # one start, no global hypotheses, no spins
    assert out.timings_ms["embed_match_ms"] > 0 and out.verification is not None  # matched for the verification
    assert pose_errors(ct.points, out.pose, truth).mtre < 1.0


def test_a_sequence_is_tracked_and_written_by_the_cli(setup, tmp_path):
    """Three frames of a femur moving 2 deg and 1.5 mm per frame: frame 0 found
    init-free, the others tracked; every verified pose within a millimetre of the
    truth; one pose JSON per frame and a poses.csv row each."""
    import nibabel as nib

    from kneereg.cli import main

    reg, knee, ct = setup
    aff = np.diag([*knee.spacing, 1.0])
    aff[:3, 3] = knee.origin
    nib.save(nib.Nifti1Image(knee.hu.astype(np.int16), aff), tmp_path / "ct.nii.gz")
    nib.save(nib.Nifti1Image(knee.labels, aff), tmp_path / "seg.nii.gz")
    proj = kneereg.Projector()
    truths = _moving(kneereg.sample_training_pose(np.random.default_rng(5)), 3)
    for i, t in enumerate(truths):
        np.save(tmp_path / f"f{i:02d}.npy", kneereg.render_drr(ct.bone.volume, t, proj))
    rc = main(["register", "--ct", str(tmp_path / "ct.nii.gz"), "--labels", str(tmp_path / "seg.nii.gz"), "--bone", "femur",
               "--xray", str(tmp_path / "f*.npy"), "--refine-volume", "attenuation", "--hypotheses", "1", "--out", str(tmp_path / "seq")])
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "seq" / "poses.csv")))
    assert [int(r["frame"]) for r in rows] == [0, 1, 2]
    docs = [json.loads((tmp_path / "seq" / f"frame_{i:05d}.json").read_text()) for i in range(3)]
    assert docs[0]["mode"] == "search"
    for i, d in enumerate(docs):
        assert d["radiographs"] == [str(tmp_path / f"f{i:02d}.npy")]
        assert (rows[i]["success"] == "True") == d["success"]
        if d["success"]:  # a verified pose is right; world = CT frame, prepared = CT frame at the bone centroid
            T = np.asarray(d["matrix"]) @ ct.bone.bone_to_ct()
            assert pose_errors(ct.points, kneereg.Pose.from_matrix(T), truths[i]).mtre < 1.0, (i, d["mode"], d["reason"])
        if i and d["mode"] != "search":
            assert d["mode"] == "tracked"
    assert sum(d["success"] for d in docs) >= 2 and any(d["mode"] == "tracked" and d["success"] for d in docs)


class _Recording:
    """The real registrar, recording where each registration starts: a tracked one's
    seed pose, None for an init-free search (register without a seed)."""

    def __init__(self, reg):
        self.reg, self.starts = reg, []

    def register(self, *args, **kw):
        self.starts.append(None if kw.get("seed") is None else kw["seed"].pose)
        return self.reg.register(*args, **kw)


def test_unverified_frames_search_only_every_nth_time(setup):
    """Frames of noise never verify: with retry_every=2 the init-free search runs on
    the 1st and 3rd of four frames only; frames with a pose to start from are tracked
    from it, the others skipped; none is a success."""
    reg, _, ct = setup
    proj = kneereg.Projector()
    rng = np.random.default_rng(0)
    frames = [([rng.uniform(0, 1, proj.shape).astype(np.float32)], [proj]) for _ in range(4)]
    counting = _Recording(reg)
    got = list(track(counting, ct, frames, options=TrackOptions(retry_every=2)))
    assert counting.starts.count(None) == 2
    assert not any(o.success for _, o, _ in got)
    assert got[0][0] == "search" and all(m in ("tracked", "skipped", "search") for m, _, _ in got)
    assert all(m == ("tracked" if got[0][1].pose is not None else "skipped") for m, _, _ in got[1:] if m != "search")


def _tissue_case(knee_seed: int, pose_seed: int):
    """A 2 mm procedural knee with a tissue-rendering femur registrar (no verification):
    the CT, the registrar, the prepared femur, its frame -> world map and a true pose."""
    from kneereg.io.ct import CT
    from kneereg.phantom import make_knee

    knee = make_knee(knee_seed, spacing=2.0)
    ct = CT.from_grid(knee.hu, knee.spacing, knee.origin, knee.labels, source="knee")
    reg = Registrar(default_model_path("femur"), refine=True, hypotheses=1, refine_options={"psf_px": 1.0}, verification=None)
    prep = reg.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, "femur")
    B = ct.bone_to_world @ prep.bone.bone_to_ct()  # prepared frame -> world
    return ct, reg, prep, B, kneereg.sample_training_pose(np.random.default_rng(pose_seed))  # (truth: prepared frame -> camera)


def test_the_other_bones_start_where_the_previous_frame_placed_them():
    """A radiograph whose patella sits 30 mm and 25 deg away from the CT's posture (far
    outside one refinement's reach from there): the femur registration places it only
    when told where it was relative to the femur (``Seed.others``, as the previous
    frame of a sequence tells it) and reports that placement for the next frame."""
    from kneereg.capture import degrade
    from kneereg.geometry import rotation_matrix
    from kneereg.phantom.articulate import bone_volumes, render_posture

    ct, reg, prep, B, truth = _tissue_case(900_105, 9)
    cam = truth.matrix @ np.linalg.inv(B)  # world -> camera
    centre = B[:3, 3]
    move = np.eye(4)  # world -> world: the patella turned 25 deg about the femur's centroid and moved 30 mm
    move[:3, :3] = rotation_matrix([0.0, 0.0, np.deg2rad(25.0)])
    move[:3, 3] = centre - move[:3, :3] @ centre + np.array([30.0, 0.0, 0.0])
    poses = {b: cam for b in ("femur", "tibia", "fibula")} | {"patella": cam @ move}
    image = degrade(render_posture(ct, bone_volumes(ct, {"femur": 1, "tibia": 2, "fibula": 3, "patella": 4}), poses, kneereg.Projector()), np.random.default_rng(1))
    rel = np.linalg.inv(B) @ move @ B  # the patella's placement relative to the femur, in the prepared frame
    name = next(n for n, _ in prep.others if "patella" in n)
    out = reg.register([image], [kneereg.Projector()], prep, refine=True, seed=Seed(truth, {name: rel}))
    placed = np.asarray(out.refinement["other_bones"][name]["pose_from_posture"])
    off = np.linalg.norm(placed[:3, 3] - rel[:3, 3])
    assert off < 3.0  # started at, and kept near, where it was
    assert pose_errors(prep.points, out.pose, truth).mtre < 2.0
    gamma = out.refinement["display_gamma"]
    assert gamma is not None and 0.4 < gamma < 0.8  # degrade's display map is gamma 0.6
    # the next frame with the map known and the coarsest level skipped: no raw-image pass,
    # the map is not estimated again, and the pose stays right
    start = kneereg.Pose.from_axis_angle(truth.rotvec + np.array([0.01, 0.0, -0.01]), truth.t + np.array([1.0, -1.0, 2.0]))
    fast = reg.register([image], [kneereg.Projector()], prep, refine=True, seed=Seed(start, {name: placed}, display_gamma=gamma, first_level=1))
    assert fast.refinement["display_gamma"] == gamma and "similarity_before" not in fast.refinement
    assert fast.refinement["linearized"]["applied"]
    assert pose_errors(prep.points, fast.pose, truth).mtre < 2.0
    # place_others=False: the other bones move with the femur exactly as carried in, unrefined
    carried = reg.register([image], [kneereg.Projector()], prep, refine=True, seed=Seed(start, {name: placed}, display_gamma=gamma, first_level=1, place_others=False))
    rep = carried.refinement["other_bones"]
    assert all(not r["applied"] and r["reason"].startswith("carried") for r in rep.values())
    np.testing.assert_allclose(np.asarray(rep[name]["pose_from_posture"]), placed, atol=1e-9)
    assert pose_errors(prep.points, carried.pose, truth).mtre < 2.0


def test_predict_pose_repeats_a_constant_screw_motion_and_refuses_jumps():
    """Poses along one screw motion (a fixed step of 3 deg and ~2 mm in the bone's frame,
    applied k times: closed form): the prediction from frames 1 and 2 is frame 3 to
    rounding; a 30 deg or a 25 mm step is a jump."""
    from kneereg.track import predict_pose

    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    step = kneereg.Pose.from_axis_angle(np.deg2rad(3.0) * axis / np.linalg.norm(axis), rng.normal(size=3))
    T0 = kneereg.sample_training_pose(rng).matrix
    frames = [kneereg.Pose.from_matrix(T0 @ np.linalg.matrix_power(step.matrix, k)) for k in range(4)]
    got = predict_pose(frames[1], frames[2])
    np.testing.assert_allclose(got.matrix, frames[3].matrix, atol=1e-9)
    assert pose_errors(np.zeros((1, 3)), frames[2], frames[3]).rotation_deg > 2.9  # the last pose itself is not the next
    turn = kneereg.Pose.from_axis_angle([np.deg2rad(30.0), 0.0, 0.0], [0.0, 0.0, 0.0])
    assert predict_pose(frames[0], kneereg.Pose.from_matrix(frames[0].matrix @ turn.matrix)) is None
    shift = kneereg.Pose.from_axis_angle([0.0, 0.0, 0.0], [0.0, 25.0, 0.0])
    assert predict_pose(frames[0], kneereg.Pose.from_matrix(frames[0].matrix @ shift.matrix)) is None


@pytest.mark.parametrize("predict", [True, False])
def test_after_two_verified_frames_the_seed_is_the_predicted_pose(setup, predict):
    """A femur moving 2 deg and 1.5 mm per frame (bone-only DRRs, frame 0 given): once
    frames 0 and 1 verified, frame 2 starts at the constant-velocity prediction --
    within half a millimetre of its truth -- instead of frame 1's pose, 1.5 mm and 2 deg
    behind; ``predict=False`` starts every frame from the last pose."""
    reg, _, ct = setup
    proj = kneereg.Projector()
    truths = _moving(kneereg.sample_training_pose(np.random.default_rng(5)), 3)
    frames = [([kneereg.render_drr(ct.bone.volume, t, proj)], [proj]) for t in truths]
    seeds = _Recording(reg)
    got = list(track(seeds, ct, frames, options=TrackOptions(predict=predict), start=truths[0]))
    assert [m for m, _, _ in got] == ["tracked"] * 3
    assert got[0][1].success and got[1][1].success, [o.reason for _, o, _ in got]
    third = pose_errors(ct.points, seeds.starts[2], truths[2]).mtre
    if predict:
        assert third < 0.5
    else:
        assert third > 1.5
        assert pose_errors(ct.points, seeds.starts[2], got[1][1].pose).mtre < 1e-9
    assert pose_errors(ct.points, got[2][1].pose, truths[2]).mtre < 1.0


def test_holding_the_tissue_at_the_seed_refines_the_bone_alike():
    """A tracked frame of two realistic radiographs, started 2 mm and 1.5 deg off: with
    the soft tissue held where the seed puts it (``Seed.hold_tissue``: rendered once per
    level, not with every probe) the bone lands within a few tenths of a millimetre of
    the truth and of where it lands with the tissue moving with it."""
    from kneereg.capture import degrade
    from kneereg.geometry import rotation_matrix
    from kneereg.phantom.articulate import bone_volumes, render_posture

    ct, reg, prep, B, truth = _tissue_case(900_107, 11)
    cam = truth.matrix @ np.linalg.inv(B)
    V = np.eye(4)  # the second view: the first turned 90 deg about its y axis through the bone
    V[:3, :3] = rotation_matrix([0.0, np.pi / 2, 0.0])
    V[:3, 3] = truth.t - V[:3, :3] @ truth.t
    vols = bone_volumes(ct, {"femur": 1, "tibia": 2, "fibula": 3, "patella": 4})
    images = [degrade(render_posture(ct, vols, dict.fromkeys(("femur", "tibia", "fibula", "patella"), c), kneereg.Projector()), np.random.default_rng(2 + j))
              for j, c in enumerate([cam, V @ cam])]
    start = kneereg.Pose.from_axis_angle(truth.rotvec + np.deg2rad([1.0, -0.8, 0.6]), truth.t + np.array([1.5, -1.0, 1.0]))
    moving, held = (reg.register(images, [kneereg.Projector()] * 2, prep, view_poses=[V], refine=True,
                                 seed=Seed(start, display_gamma=0.6, first_level=1, hold_tissue=h)).pose for h in (False, True))
    assert pose_errors(prep.points, held, truth).mtre < 0.3
    assert pose_errors(prep.points, held, moving).mtre < 0.3
    assert pose_errors(prep.points, start, truth).mtre > 1.5  # (it did move)
