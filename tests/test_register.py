"""End-to-end registration with the shipped femur model on a held-out phantom."""

import json

import numpy as np
import pytest

import kneereg
from kneereg.metrics import correspondence_accuracy, pose_errors
from kneereg.register import Registrar, default_model_path


@pytest.fixture(scope="module")
def setup():
    from kneereg.phantom import make_knee

    reg = Registrar(default_model_path("femur"), refine_volume="attenuation")  # test images are bone-only DRRs
    knee = make_knee(900_101)  # outside every training seed range
    ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    return reg, knee, ct


def test_global_solve_then_refinement(setup):
    reg, _, ct = setup
    proj = kneereg.Projector()
    rng = np.random.default_rng(7)
    in_plane, accs, refined = [], [], []
    for _ in range(4):
        truth = kneereg.sample_training_pose(rng)
        image = kneereg.render_drr(ct.bone.volume, truth, proj)
        out = reg.register([image], [proj], ct)
        m = out.matches[0]
        accs.append(correspondence_accuracy(m["uv"], m["points"], truth, proj))
        # a single-view global pose is solved but not verified (its depth is loose)
        assert out.pose is not None, out.reason
        in_plane.append(pose_errors(ct.points, out.pose, truth).in_plane)
        ref = reg.register([image], [proj], ct, refine=True)
        assert ref.refinement is not None
        assert ref.refinement["similarity_after"] >= ref.refinement["similarity_before"] or not ref.refinement["applied"]
        refined.append(pose_errors(ct.points, ref.pose, truth).mtre)
        if ref.hypotheses is not None:  # several global poses were refined: the rule that picked one
            sims = [h["similarity"] if h["similarity"] is not None else -np.inf for h in ref.hypotheses]
            spins = [h["spin_deg"] for h in ref.hypotheses]
            assert [h["source"] for h in ref.hypotheses] == ["global"] * (len(spins) - len(reg.schedule_options.spin_deg)) + ["spin"] * len(reg.schedule_options.spin_deg)
            # the consensus hypotheses (spin 0), then the best one turned by each spin
            assert spins[-len(reg.schedule_options.spin_deg):] == list(reg.schedule_options.spin_deg)
            assert 1 + len(reg.schedule_options.spin_deg) <= len(sims) <= reg.schedule_options.hypotheses + len(reg.schedule_options.spin_deg)
            k = [np.allclose(h["pose_ct"], ref.pose_ct.matrix) for h in ref.hypotheses].index(True)
            assert k == 0 or (sims[k] == max(sims[1:]) and sims[k] > sims[0] + reg.schedule_options.hypothesis_margin)
    # chance for a match within 3 px is the 3-px disc over the bone's silhouette
    # (~28 px^2 / ~2000 px^2, about 1.5%); a pose from random matches is >50 mm off
    assert np.mean(accs) > 0.2, accs
    assert np.median(in_plane) < 20.0, in_plane
    # from the global pose, intensity refinement reaches the truth on part of the cases
    assert min(refined) < 0.5, refined


def test_two_views_beat_one_in_depth(setup):
    reg, _, ct = setup
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(11))
    lateral = kneereg.Pose(truth.R @ kneereg.geometry.rotation_matrix([0, 0, np.pi / 2]), truth.t)
    images = kneereg.render_drr(ct.bone.volume, [truth, lateral], proj)
    one = reg.register([images[0]], [proj], ct)
    two = reg.register(list(images), [proj, proj], ct, view_poses=[(lateral @ truth.inverse()).matrix])
    assert two.pose is not None, two.reason  # solved; whether it is verified is kneereg.verify's call
    d2 = pose_errors(ct.points, two.pose, truth)
    assert d2.mtre < 10.0, d2
    if one.pose is not None:
        assert d2.depth <= pose_errors(ct.points, one.pose, truth).depth + 1.0
    # the single-view covariance says depth is the weak axis
    if one.pose is not None and one.std_translation_mm is not None:
        assert one.std_translation_mm[2] > one.std_translation_mm[:2].max()


def test_bad_inputs(setup):
    reg, knee, ct = setup
    proj = kneereg.Projector()
    with pytest.raises(ValueError, match="shape"):
        reg.register([np.random.default_rng(1).random((64, 64)).astype(np.float32)], [proj], ct)
    with pytest.raises(ValueError, match="trained for 'femur'"):
        reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "patella")
    with pytest.raises(ValueError, match="label"):
        reg.prepare_arrays(knee.hu, np.zeros_like(knee.labels), knee.spacing, knee.origin, "femur")
    flat = reg.register([np.zeros((128, 128), np.float32)], [proj], ct)
    assert not flat.success and flat.reason
    noise = reg.register([np.random.default_rng(0).random((128, 128)).astype(np.float32)], [proj], ct)
    assert not noise.success or noise.pose is not None  # never success without a pose


def test_register_cli_writes_world_pose(setup, tmp_path, capsys):
    import nibabel as nib

    from kneereg.cli import main

    reg, knee, ct = setup
    shift = np.array([12.0, -30.0, 250.0])  # the file's world origin differs from the bone frame
    aff = np.diag([*knee.spacing, 1.0])
    aff[:3, 3] = knee.origin + shift
    nib.save(nib.Nifti1Image(knee.hu.astype(np.int16), aff), tmp_path / "ct.nii.gz")
    nib.save(nib.Nifti1Image(knee.labels, aff), tmp_path / "seg.nii.gz")
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(3))  # prepared bone -> camera
    np.save(tmp_path / "ap.npy", kneereg.render_drr(ct.bone.volume, truth, proj))
    rc = main(["register", "--ct", str(tmp_path / "ct.nii.gz"), "--labels", str(tmp_path / "seg.nii.gz"), "--bone", "femur", "--xray", str(tmp_path / "ap.npy"), "--out", str(tmp_path / "pose.json"), "--overlay", str(tmp_path / "ov.png")])
    doc = json.loads((tmp_path / "pose.json").read_text())
    # a failed verification is a reported outcome, not an error exit
    assert rc == 0 and "success" in doc and "timings_ms" in doc and "p_success" in doc and "verification" in doc
    assert ("matrix" in doc) == doc["success"] and ("unverified_matrix" in doc) == (not doc["success"] and doc["verification"] is not None)
    from kneereg.io.atomic import umask_mode

    assert (tmp_path / "pose.json").stat().st_mode & 0o777 == umask_mode()  # the user's umask, not mkstemp's 0600
    if doc["success"]:
        # world -> camera: a femur voxel's world position maps where the truth puts it
        world_to_bone = ct.bone.ct_to_bone.copy()
        world_to_bone[:3, 3] -= shift  # world = CT frame + shift
        T_true = truth.matrix @ world_to_bone
        x = np.c_[ct.points[:200] + ct.bone.centroid_ct + shift, np.ones(200)]
        err = np.linalg.norm((x @ np.asarray(doc["matrix"]).T - x @ T_true.T)[:, :3], axis=1).mean()
        assert err < 60.0  # same frame (a frame mix-up is off by >= the 250 mm shift)
        assert (tmp_path / "ov.png").stat().st_size > 0
    # with refinement and a spin: every hypothesis' pose is written in the same world
    # frame as "matrix", and the returned pose is one of them
    rc = main(["register", "--ct", str(tmp_path / "ct.nii.gz"), "--labels", str(tmp_path / "seg.nii.gz"), "--bone", "femur", "--xray", str(tmp_path / "ap.npy"),
               "--out", str(tmp_path / "refined.json"), "--refine", "--refine-volume", "attenuation", "--hypotheses", "1", "--spin-deg", "30"])
    doc = json.loads((tmp_path / "refined.json").read_text())
    assert "femur: global solve done in" in capsys.readouterr().err  # a refined registration reports its progress
    if doc["success"]:
        hyps = doc["hypotheses"]
        assert [h["spin_deg"] for h in hyps] == [0.0, 30.0]
        assert any(np.allclose(h["matrix"], doc["matrix"]) for h in hyps)
        assert all("pose_ct" not in h for h in hyps)


def test_similarity_verification_rejects_a_pose_that_does_not_explain_the_image(setup):
    reg, knee, _ = setup
    strict = Registrar(reg.model, refine_volume="attenuation", min_similarity=0.9)
    ct = strict.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(3))
    image = kneereg.render_drr(ct.bone.volume, truth, proj)
    near = truth @ kneereg.Pose.from_axis_angle(np.radians([1.0, -1.0, 0.5]), [1.5, -1.0, 2.0])  # about the bone centre
    ok = strict.refine_from([image], [proj], ct, near)
    assert ok.success, ok.reason
    assert ok.refinement["similarity_after"] > 0.9
    # turned 150 deg and 40 mm off: beyond the capture range, so the best similarity stays low
    far = truth @ kneereg.Pose.from_axis_angle(np.radians([150.0, 0.0, 0.0]), [40.0, 0.0, 0.0])
    bad = strict.refine_from([image], [proj], ct, far)
    assert not bad.success
    assert "similarity" in bad.reason
    with pytest.raises(ValueError, match="min_similarity"):
        Registrar(reg.model, min_similarity=2.0)
    with pytest.raises(ValueError, match="unknown.*'local_sigmaa'"):
        Registrar(reg.model, refine_options={"local_sigmaa": 2.0})
    with pytest.raises(ValueError, match="set by the registrar"):
        Registrar(reg.model, refine_options={"volume": None})
    with pytest.raises(ValueError, match="psf_px"):
        Registrar(reg.model, refine_options={"psf_px": -0.5})
    with pytest.raises(ValueError, match="spin_deg"):
        Registrar(reg.model, spin_deg=[20.0, float("nan")])
    assert Registrar(reg.model, spin_deg=None).schedule_options.spin_deg == ()


def test_long_axis_is_the_principal_direction():
    """The spin hypotheses turn about the bone's long axis: closed form on an elongated
    point cloud along a known direction."""
    from kneereg.register import _long_axis

    rng = np.random.default_rng(0)
    d = np.array([0.3, -0.5, 0.81])
    d /= np.linalg.norm(d)
    pts = rng.normal(size=(4000, 3)) * 5.0 + rng.uniform(-80, 80, size=(4000, 1)) * d + 17.0
    assert abs(float(_long_axis(pts) @ d)) > 0.999


def test_in_view_share_is_the_share_of_points_between_source_and_detector_and_on_it():
    """Closed form on a grid of points 1 mm apart: centred at 700 mm every point is in
    view; moved sideways by half the field of view (at that depth) half are; pushed
    beyond the detector or behind the source, none; two views take the lesser share."""
    from kneereg.hypotheses import in_view_share

    proj = kneereg.Projector()  # 128 px x 1.6 mm at 1000 mm: 143.36 mm wide at 700 mm
    g = np.arange(-19.5, 20.0, 1.0)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    at = lambda x, z: kneereg.Pose(np.eye(3), np.array([x, 0.0, z]))  # noqa: E731
    assert in_view_share(at(0.0, 700.0), pts, [proj], [np.eye(4)]) == 1.0
    half_fov = 0.5 * 128 * 1.6 * 700.0 / 1000.0
    # the bone's centre on the image's edge: the points with x < 0 (half of them) project onto it
    assert in_view_share(at(half_fov, 700.0), pts, [proj], [np.eye(4)]) == pytest.approx(0.5, abs=0.03)
    assert in_view_share(at(0.0, 1100.0), pts, [proj], [np.eye(4)]) == 0.0  # beyond the detector
    assert in_view_share(at(0.0, -700.0), pts, [proj], [np.eye(4)]) == 0.0  # behind the source
    shift = np.eye(4)
    shift[0, 3] = 500.0  # a second view that sees the same pose 500 mm off its axis
    assert in_view_share(at(0.0, 700.0), pts, [proj, proj], [np.eye(4), shift]) == 0.0
    assert in_view_share(at(0.0, 700.0), np.zeros((0, 3)), [proj], [np.eye(4)]) == 0.0


def test_an_out_of_view_hypothesis_ranks_last(setup):
    """However similar, a hypothesis that puts the bone off the detector ranks -inf (a
    pose the image cannot show); ``min_in_view=0`` ranks it by its similarity."""
    from kneereg.register import Registration

    reg, _, ct = setup
    proj = kneereg.Projector()
    rep = {"applied": True, "similarity_before": 0.2, "similarity_after": 0.9}
    off = Registration(True, "ok", kneereg.Pose(np.eye(3), np.array([400.0, 0.0, 700.0])), None, None, None, None, [], [], {}, refinement=rep)
    on = Registration(True, "ok", kneereg.Pose(np.eye(3), np.array([0.0, 0.0, 700.0])), None, None, None, None, [], [], {}, refinement=dict(rep))
    assert reg._rank(off, ct.points, [proj], [np.eye(4)]) == float("-inf")
    assert reg._rank(on, ct.points, [proj], [np.eye(4)]) == 0.9
    assert Registrar(reg.model, min_in_view=0.0)._rank(off, ct.points, [proj], [np.eye(4)]) == 0.9
    with pytest.raises(ValueError, match="min_in_view"):
        Registrar(reg.model, min_in_view=1.5)


def test_radiograph_display_map_is_estimated_and_undone(setup):
    """A tissue registrar refines a realistic radiograph (display gamma 0.6), estimates
    the map at the refined pose, undoes it and refines again; the report nests that pass."""
    from kneereg.capture import realistic_radiograph
    from kneereg.io.ct import hu_to_mu

    reg, knee, _ = setup
    tissue = Registrar(reg.model, refine_volume="tissue", refine_options={"psf_px": 1.0})
    ct = tissue.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(11), sod=700.0)
    whole = kneereg.Volume(hu_to_mu(knee.hu), knee.spacing, knee.origin)
    image = realistic_radiograph(whole, kneereg.Pose.from_matrix(truth.matrix @ ct.bone.ct_to_bone), proj, np.random.default_rng(1), gamma=0.6)
    near = truth @ kneereg.Pose.from_axis_angle(np.radians([1.0, -0.5, 0.5]), [1.0, -1.0, 1.0])
    out = tissue.refine_from([image], [proj], ct, near)
    rep = out.refinement
    assert rep is not None and "linearized" in rep and rep["linearized"]["similarity_after"] is not None
    assert 0.4 < rep["display_gamma"] < 0.9, rep["display_gamma"]
    err = pose_errors(ct.points, out.pose, truth)
    assert out.success and err.in_plane < 1.0 and err.mtre < 5.0, err  # one view: depth is the weak part
    # the other bones were placed by their own refinements, reported as a move from the CT's posture
    assert set(rep["other_bones"]) == {name for name, _ in ct.others} and "tibia+fibula" in rep["other_bones"]
    for placed in rep["other_bones"].values():
        assert np.asarray(placed["pose_from_posture"]).shape == (4, 4)
    # bone-only DRRs are left alone; a bad exponent is refused up front
    assert "display_gamma" not in (reg.refine_from([kneereg.render_drr(ct.bone.volume, truth, proj)], [proj], ct, near).refinement or {})
    for bad in (0.0, -1.0, "gamma", float("nan")):
        with pytest.raises(ValueError, match="display_gamma"):
            Registrar(reg.model, display_gamma=bad)
    with pytest.raises(ValueError, match="context_voxel_mm"):
        Registrar(reg.model, context_voxel_mm=0.0)
    for kw in ({"other_bones": "all"}, {"finish": 0}, {"finish": 1.5}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            Registrar(reg.model, **kw)


def test_screening_finishes_only_the_best_hypotheses(setup):
    """``finish=2``: every hypothesis is refined on the coarse levels, only the best
    consensus and the most similar other at full resolution; only finished ones compete."""
    _, _, ct = setup
    out, truth = _refined_with(setup, finish=2)
    hyp = out.hypotheses
    assert hyp is not None and len(hyp) > 2
    done = [h for h in hyp if h["finished"]]
    assert len(done) == 2 and hyp[0]["finished"]
    assert all(h["similarity"] is None for h in hyp if not h["finished"]) and all(h["screen_similarity"] is not None for h in hyp)
    others = [h["screen_similarity"] for h in hyp[1:]]
    assert [h for h in hyp[1:] if h["finished"]][0]["screen_similarity"] == max(others)
    assert out.refinement is not None and "screen" in out.refinement  # the finished pass nests its screening
    assert out.success and pose_errors(ct.points, out.pose, truth).in_plane < 5.0


def test_hypotheses_to_finish_merge_those_the_screen_brought_together():
    """Closed form: poses shifted by known distances; the best consensus first, then by
    screened similarity, a pose within ``merge_mm`` of one already chosen is merged into it."""
    from kneereg.hypotheses import _to_finish
    from kneereg.outcome import Registration

    pts = np.random.default_rng(0).normal(size=(50, 3)) * 20.0
    shifts = [0.0, 1.5, 6.0, 7.0, 30.0]  # mm along x: every point moves by exactly this much
    cands = [Registration(True, "ok", kneereg.Pose(np.eye(3), np.array([d, 0.0, 700.0])), None, None, None, None, [], [], {}) for d in shifts]
    sims = [0.1, 0.9, 0.5, 0.8, 0.2]
    finished, merged = _to_finish(cands, sims, pts, None, 2.0)
    # order 0, 1, 3, 2, 4: 1 is 1.5 mm from 0, 2 is 1 mm from 3 (chosen before it, more similar)
    assert finished == [0, 3, 4] and merged == {1: 0, 2: 3}
    assert _to_finish(cands, sims, pts, None, None) == ([0, 1, 3, 2, 4], {})
    assert _to_finish(cands, sims, pts, 2, 2.0) == ([0, 3], {1: 0})


def test_merging_finishes_one_hypothesis_per_screened_group(setup):
    """``merge_mm``: every hypothesis is screened on the coarse levels, the merged ones are
    not finished (no similarity: they cannot be chosen or be the runner-up); the pose is
    still found, and the shipped calibration, fitted without merging, does not vouch for it."""
    _, _, ct = setup
    out, truth = _refined_with(setup, merge_mm=2.0)
    hyp = out.hypotheses
    assert hyp is not None and len(hyp) > 2 and hyp[0]["finished"]
    assert all(h["screen_similarity"] is not None for h in hyp)
    for h in hyp:
        if h["merged_into"] is not None:
            assert not h["finished"] and h["similarity"] is None and hyp[h["merged_into"]]["finished"]
        else:
            assert h["finished"]
    assert pose_errors(ct.points, out.pose, truth).mtre < 5.0
    assert not out.success and "merge_mm" in out.reason and out.p_success is not None


@pytest.mark.parametrize("name, stored, value, off", [("merge_mm", 2.0, 2.0, None), ("others_flexion_deg", [-25, 0, 25], (-25.0, 0.0, 25.0), ())])
def test_a_calibration_sets_the_registrars_calibrated_schedule(setup, tmp_path, name, stored, value, off):
    """The calibration's ``meta`` settings of CALIBRATED_SCHEDULE are the registrar's
    defaults (its features were measured so); an explicit value wins."""
    from kneereg.register import CALIBRATED_SCHEDULE
    from kneereg.verify import CALIBRATION_DIR

    assert name in CALIBRATED_SCHEDULE
    reg, _, _ = setup
    src = CALIBRATION_DIR / "femur.json"
    d = json.loads(src.read_text())
    d["meta"][name] = stored
    f = tmp_path / "femur.json"
    f.write_text(json.dumps(d))
    assert getattr(Registrar(reg.model, verification=f).schedule_options, name) == value
    assert getattr(Registrar(reg.model, verification=f, **{name: off}).schedule_options, name) == off
    del d["meta"][name]
    f.write_text(json.dumps(d))
    assert getattr(Registrar(reg.model, verification=f).schedule_options, name) == off


def _refined_with(setup, **options):
    """The registration of one bone-only DRR (a fixed training-range pose) by a refining
    registrar with ``options``, and the true pose."""
    reg, _, ct = setup
    registrar = Registrar(reg.model, refine_volume="attenuation", refine=True, **options)
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(7))
    return registrar.register([kneereg.render_drr(ct.bone.volume, truth, proj)], [proj], registrar.prepare_arrays(*_knee_arrays(setup))), truth


def _knee_arrays(setup):
    _, knee, _ = setup
    return knee.hu, knee.labels, knee.spacing, knee.origin, "femur"


def test_last_pass_widens_only_the_finest_window(setup):
    """The last pass (linearised radiograph, other bones placed) widens the finest
    level's local window to LAST_PASS_FINE_SIGMA, for any number of levels, and the
    user's ``last_pass_options`` win."""
    from kneereg.register import LAST_PASS_FINE_SIGMA, REFINE_DEFAULTS

    reg, _, _ = setup
    assert Registrar(reg.model)._last_pass_options()["local_sigma"] == (*REFINE_DEFAULTS["local_sigma"][:-1], LAST_PASS_FINE_SIGMA)
    two = Registrar(reg.model, refine_options={"levels": (0.5, 1.0), "local_sigma": 2.0, "max_iters": 10})
    assert two._last_pass_options()["local_sigma"] == (2.0, LAST_PASS_FINE_SIGMA)
    wide = Registrar(reg.model, refine_options={"local_sigma": 5.0})
    assert wide._last_pass_options()["local_sigma"] == (5.0, 5.0, 5.0)  # never narrower
    assert Registrar(reg.model, last_pass_options={"local_sigma": 1.0})._last_pass_options()["local_sigma"] == 1.0


def _exact_matches(ct, proj: kneereg.Projector, rng: np.random.Generator, T: np.ndarray, n: int) -> dict:
    """``n`` of the CT's points and their exact projections under ``T`` (bone -> camera),
    in the layout of :meth:`Registrar.match`."""
    x = ct.points[rng.choice(len(ct.points), n, replace=False)].astype(np.float64)
    xc = x @ T[:3, :3].T + T[:3, 3]
    uv = xc[:, :2] / xc[:, 2:] * proj.K[0, 0] + proj.K[0, 2]
    return {"uv": uv, "points": x, "weights": np.ones(n), "point_index": np.arange(n)}


def test_each_views_own_consensus_competes_when_another_view_outvotes_it(setup):
    """View 0's matches fit the truth, view 1's (twice as many) a pose 40 deg off: the
    joint solve follows view 1, and view 0's own solve is added as a hypothesis, in the
    first view's frame; view 1's own solve repeats the joint one and is skipped."""
    reg, _, ct = setup
    proj = kneereg.Projector()
    rng = np.random.default_rng(5)
    truth = kneereg.sample_training_pose(rng)
    rel = kneereg.Pose(kneereg.geometry.rotation_matrix([0, np.pi / 2, 0]), [0.0, 0.0, 0.0]).matrix  # view 0 camera -> view 1 camera
    wrong = truth @ kneereg.Pose.from_axis_angle(np.radians([0.0, 0.0, 40.0]), [8.0, -5.0, 0.0])

    def matches(pose: kneereg.Pose, view_rel: np.ndarray, n: int) -> dict:
        return _exact_matches(ct, proj, rng, view_rel @ pose.matrix, n)

    ms = [matches(truth, np.eye(4), 300), matches(wrong, rel, 600)]
    rels = [np.eye(4), rel]
    joint = reg._solve(ms, [proj, proj], rels, [np.ones(300, bool), np.ones(600, bool)])
    assert joint.success and pose_errors(ct.points, joint.pose, wrong).mtre < 1e-3
    added = reg._view_hypotheses(ms, [proj, proj], rels, [joint])
    assert [v for v, _ in added] == [0]
    (_, h), = added
    assert pose_errors(ct.points, h.pose, truth).mtre < 1e-3
    assert h.inliers[0].sum() == 300 and not h.inliers[1].any() and h.covariance is None
    # a view with too few matches adds nothing; without the joint pose both views add one
    few = reg._view_hypotheses([ms[0], {k: v[:3] for k, v in ms[1].items()}], [proj, proj], rels, [])
    assert [v for v, _ in few] == [0]
    both = reg._view_hypotheses(ms, [proj, proj], rels, [])
    assert [v for v, _ in both] == [0, 1]
    assert pose_errors(ct.points, both[1][1].pose, wrong).mtre < 1e-3
    # a view's solve that repeats a joint hypothesis is kept aside for the second look
    repeats: list = []
    added = reg._view_hypotheses(ms, [proj, proj], rels, [joint], repeats)
    assert [v for v, _ in added] == [0] and [v for v, _ in repeats] == [1]
    assert pose_errors(ct.points, repeats[0][1].pose, wrong).mtre < 1e-3
    assert repeats[0][1].inliers[1].sum() > 500 and not repeats[0][1].inliers[0].any()


def test_an_unverified_two_view_registration_takes_a_second_look(setup, monkeypatch):
    """View 1's own solve repeats the (wrong) joint pose, so it is not refined on its view
    first; when nothing verifies (here: a similarity floor no image reaches) it is refined
    as a view hypothesis after all, listed as the second look, and the first answer and
    its reason stand because the second does not verify either."""
    reg, _, ct = setup
    proj = kneereg.Projector()
    rng = np.random.default_rng(5)
    truth = kneereg.sample_training_pose(rng)
    lateral = kneereg.Pose(truth.R @ kneereg.geometry.rotation_matrix([0, 0, np.pi / 2]), truth.t)
    rel = (lateral @ truth.inverse()).matrix
    wrong = truth @ kneereg.Pose.from_axis_angle(np.radians([0.0, 0.0, 40.0]), [8.0, -5.0, 0.0])

    def matches(pose: kneereg.Pose, view_rel: np.ndarray, n: int) -> dict:
        return _exact_matches(ct, proj, rng, view_rel @ pose.matrix, n)

    images = [im + rng.normal(0.0, 0.05 * im.max(), im.shape) for im in kneereg.render_drr(ct.bone.volume, [truth, lateral], proj)]
    fixed = iter([matches(truth, np.eye(4), 300), matches(wrong, rel, 600)])
    strict = Registrar(reg.model, refine_volume="attenuation", refine=True, hypotheses=1, spin_deg=(), min_similarity=1.0,
                       refine_options={"max_iters": (4, 3, 2)})
    real = strict.match
    # the model's own match maps (foreground confidence, ...), these correspondences
    monkeypatch.setattr(strict, "match", lambda image, projector, prepared: {**real(image, projector, prepared), **next(fixed)})
    out = strict.register(images, [proj, proj], ct, [rel])
    assert not out.success and "similarity" in out.reason
    looks = [h for h in out.hypotheses if h["source"] == "view (second look)"]
    assert [h["view"] for h in looks] == [1] and "min_similarity" in looks[0]["reason"]  # refined, then held to the floor
    assert [h["source"] for h in out.hypotheses][:2] == ["global", "view"] and "second_look_ms" in out.timings_ms
    assert sum(h["chosen"] for h in out.hypotheses) == 1


def test_a_views_own_hypothesis_is_registered_on_that_view_before_the_joint_refinement(setup):
    """A one-view pose 40 mm off along its own ray (exact in that view, 40 mm sideways in
    the lateral one): the joint refinement cannot reach it; refined on its own view
    first, then jointly, it ends at the truth."""
    from kneereg.register import Registration

    reg, _, ct = setup
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(11))
    lateral = kneereg.Pose(truth.R @ kneereg.geometry.rotation_matrix([0, 0, np.pi / 2]), truth.t)
    rel = [np.eye(4), (lateral @ truth.inverse()).matrix]
    images = list(kneereg.render_drr(ct.bone.volume, [truth, lateral], proj))
    vol = reg._refine_volume(ct)
    start = kneereg.Pose(truth.R, truth.t * (1.0 + 40.0 / np.linalg.norm(truth.t)))
    joint, first = (Registration(True, "ok", start, None, None, None, None, [], [], {}) for _ in range(2))
    reg._refine(joint, images, [proj, proj], vol, rel)
    assert pose_errors(ct.points, joint.pose, truth).mtre > 20.0
    reg._refine_in_view(first, 0, ct.points, images, [proj, proj], vol, rel)
    reg._refine(first, images, [proj, proj], vol, rel)
    assert pose_errors(ct.points, first.pose, truth).mtre < 0.5



def test_a_given_start_competes_as_a_hypothesis(setup):
    """``starts`` (the knee registration's flexion starts) are refined beside the global
    hypotheses: one more hypothesis, reported as from a start after the global ones and
    before the spins, exactly one marked chosen, and from near the truth
    the registration ends within a millimetre of it."""
    reg, _, ct = setup
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(23))
    image = kneereg.render_drr(ct.bone.volume, truth, proj)
    start = kneereg.Pose(truth.R, truth.t + np.array([1.5, -1.0, 3.0]))
    plain = reg.register([image], [proj], ct, refine=True)
    out = reg.register([image], [proj], ct, refine=True, starts=[start])
    assert len(out.hypotheses) == len(plain.hypotheses) + 1
    assert sum(h["chosen"] for h in out.hypotheses) == 1
    sources = [h["source"] for h in out.hypotheses]
    k = sources.index("start")
    assert sources.count("start") == 1 and sources[:k] + sources[k + 1 :] == [h["source"] for h in plain.hypotheses]
    assert set(sources[:k]) <= {"global", "view"} and set(sources[k + 1 :]) <= {"spin"}
    assert pose_errors(ct.points, out.pose, truth).mtre < 1.0


def test_polish_refines_the_finest_level_with_the_given_bones_held(setup):
    """``polish`` (the knee's joint pass): from a pose 1.5 mm off, one finest-level pass
    brings it back, reports itself and stands in for the last pass; a registration
    without refinement is refused."""
    from dataclasses import replace

    reg, _, ct = setup
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(29))
    image = kneereg.render_drr(ct.bone.volume, truth, proj)
    out = reg.register([image], [proj], ct, refine=True)
    off = replace(out, pose=kneereg.Pose(truth.R, truth.t + np.array([1.5, 0.0, 0.0])), timings_ms={})
    reg.polish(off, [image], [proj], ct, [np.eye(4)], fixed=[], report_as="joint_pass")
    assert off.refinement["joint_pass"]["applied"] and off.refinement["linearized"] is off.refinement["joint_pass"]
    assert pose_errors(ct.points, off.pose, truth).mtre < 0.3 and "joint_pass_ms" in off.timings_ms
    with pytest.raises(ValueError, match="refined registration"):
        reg.polish(replace(out, refinement=None), [image], [proj], ct, [np.eye(4)], fixed=[])
