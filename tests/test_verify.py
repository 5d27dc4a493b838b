"""Verification: the logistic fit, thresholds, interval scales, and the features on a
real registration (a pose off by a known amount, noise, an empty image)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import kneereg
import kneereg.phantom
from kneereg.calibrate import _std_tables, _threshold_for_precision, fit_calibration, fit_logistic, reliability
from kneereg.verify import FEATURES, Calibration, calibration_for, verification_features


def test_logistic_fit_is_a_stationary_point_of_the_penalised_likelihood() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 3)) * [1.0, 5.0, 0.1] + [0.0, 3.0, -1.0]
    true_w = np.array([2.0, -0.3, 10.0])
    y = (rng.random(400) < 1 / (1 + np.exp(-(x @ true_w + 10.0)))).astype(float)  # +10 centres the logit (x[:, 2] ~ -1): both classes present
    mean, scale, coef, b = fit_logistic(x, y, l2=1.0)
    z = (x - mean) / scale
    p = 1 / (1 + np.exp(-(z @ coef + b)))
    grad = np.concatenate([z.T @ (p - y) + coef, [np.sum(p - y)]])
    assert np.abs(grad).max() < 1e-3 * len(y)
    # the fitted direction agrees with the generating one (in raw units)
    w_raw = coef / scale
    assert np.dot(w_raw, true_w) / np.linalg.norm(w_raw) / np.linalg.norm(true_w) > 0.95


def test_threshold_reaches_the_precision_asked_for() -> None:
    p = np.array([0.1, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99])
    y = np.array([0, 1, 0, 1, 1, 1, 1], dtype=float)
    assert _threshold_for_precision(p, y, 0.99) == pytest.approx(0.8)
    assert _threshold_for_precision(p, y, 0.5) == pytest.approx(0.5)


def test_interval_scale_recovers_a_known_underestimate() -> None:
    rng = np.random.default_rng(1)
    rows = []
    for i in range(4000):
        sd = rng.uniform(0.5, 2.0, 4)
        err = rng.normal(0.0, 3.0 * sd)  # the raw SDs are 3x too small
        rows.append({"setting": "global-2", "mtre": 1.0, "knee": f"k{i % 20}", **{f"err_{c}": e for c, e in zip("xyz", err[:3])},
                     "err_rot": abs(err[3]), **{f"sd_{c}": s for c, s in zip(("x", "y", "z", "rot"), sd)}})
    scale, default, floor = _std_tables(rows, np.ones(len(rows), bool))
    np.testing.assert_allclose(scale["global-2"], 3.0, rtol=0.08)
    assert "global-2" in default and max(floor["global-2"]) < 0.5  # small beside the errors (SD >= 1.5)


def test_interval_model_recovers_an_error_floor() -> None:
    """Errors with a floor no raw SD foresees, err ~ N(0, (2 sd)^2 + 0.5^2): the fit
    finds both, and its 95% intervals cover ~95% of fresh errors at every raw SD."""
    from kneereg.calibrate import _sd_model

    rng = np.random.default_rng(4)
    sd = rng.uniform(0.05, 2.0, 6000)
    err = rng.normal(0.0, np.hypot(2.0 * sd, 0.5))
    k, f = _sd_model(err, sd)
    assert k == pytest.approx(2.0, rel=0.1) and f == pytest.approx(0.5, rel=0.2)
    fresh = rng.normal(0.0, np.hypot(2.0 * sd, 0.5))
    inside = np.abs(fresh) <= 1.96 * np.hypot(k * sd, f)
    small = sd < 0.2  # where a factor alone would give intervals far too narrow
    assert 0.93 <= inside.mean() <= 0.97 and 0.9 <= inside[small].mean() <= 0.99


def test_covering_quantile_is_the_conformal_order_statistic() -> None:
    from kneereg.calibrate import _covering

    z = np.arange(1.0, 40.0)  # 39 values: ceil(40 * 0.95) = 38th smallest
    assert _covering(-z) == 38.0 and _covering(z[:19]) == 19.0 and _covering(z[:5]) == 5.0


def test_out_of_fold_intervals_hold_on_new_knees() -> None:
    """Ten calibration knees of four poses whose errors share a per-knee scale (a knee is
    easy or hard as a whole): the interval scale from leave-one-knee-out z-scores covers
    ~95% of a new knee's errors, the in-sample one less."""
    from kneereg.calibrate import Z95, _sd_model

    rng = np.random.default_rng(7)
    inside, oof = [], []
    for _ in range(40):
        sd = rng.uniform(0.5, 2.0, (10, 4))
        err = rng.normal(0.0, np.exp(rng.normal(0.0, 0.5, 10))[:, None] * sd)
        fresh_sd = rng.uniform(0.5, 2.0, 2000)
        fresh = rng.normal(0.0, np.exp(rng.normal(0.0, 0.5, 2000)) * fresh_sd)
        for out, knees in ((inside, None), (oof, np.repeat(np.arange(10), 4))):
            k, f = _sd_model(err.ravel(), sd.ravel(), knees)
            out.append(np.mean(np.abs(fresh) <= Z95 * np.hypot(k * fresh_sd, f)))
    assert np.mean(oof) >= 0.94 and np.mean(oof) > np.mean(inside) + 0.01


def test_each_image_kind_gets_its_own_interval_scale() -> None:
    """Radiographs' errors wider than bone-only DRRs' at the same raw SDs: each kind's
    factor recovers its own underestimate, and a row is scaled by its kind's."""
    from kneereg.calibrate import calibrated_sd

    rng = np.random.default_rng(3)
    rows = []
    for i in range(4000):
        bone_only = i % 2 == 0
        sd = rng.uniform(0.5, 2.0, 4)
        err = rng.normal(0.0, (1.5 if bone_only else 4.0) * sd)
        rows.append({"setting": "refined-2", "bone_only": float(bone_only), "mtre": 1.0, "knee": f"k{i % 20}",  # 20 knees: out-of-fold by knee
                     **{f"err_{c}": e for c, e in zip("xyz", err[:3])},
                     "err_rot": abs(err[3]), **{f"sd_{c}": s for c, s in zip(("x", "y", "z", "rot"), sd)}})
    scale, _, _ = _std_tables(rows, np.ones(len(rows), bool))
    np.testing.assert_allclose(scale["refined-2 drr"], 1.5, rtol=0.08)
    np.testing.assert_allclose(scale["refined-2 radiograph"], 4.0, rtol=0.08)
    cal = Calibration(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), np.zeros(len(FEATURES)), 0.0, 0.5, std_scale=scale)
    one = {**rows[1], **{f"sd_{c}": 1.0 for c in ("x", "y", "z", "rot")}}
    np.testing.assert_allclose(calibrated_sd(one, cal), scale["refined-2 radiograph"])
    old = Calibration(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), np.zeros(len(FEATURES)), 0.0, 0.5, std_scale={"refined-2": [2.0] * 4})
    np.testing.assert_allclose(calibrated_sd(one, old), 2.0)  # a calibration fitted before the split still applies


def _rows(n: int, rng: np.random.Generator) -> list[dict]:
    rows = []
    for i in range(n):
        right = i % 2 == 0
        f = {k: rng.normal(0.0, 0.1) for k in FEATURES}
        f["silhouette_iou"] = rng.uniform(0.7, 0.95) if right else rng.uniform(0.1, 0.6)
        rows.append({"setting": "refined-1", "has_pose": True, "mtre": 1.0 if right else 30.0, **f,
                     **{f"err_{c}": rng.normal(0, 1) for c in "xyz"}, "err_rot": abs(rng.normal(0, 1)),
                     **{f"sd_{c}": 1.0 for c in ("x", "y", "z", "rot")}})
    return rows


def test_a_setting_with_too_few_accepted_calibration_registrations_vouches_for_none(tmp_path) -> None:
    """The fit records how many registrations each setting accepted; a setting below
    MIN_SUPPORT is reported failed however high p is, and the counts round-trip."""
    from kneereg.verify import MIN_SUPPORT

    rows = _rows(60, np.random.default_rng(2))
    cal = fit_calibration(rows)
    assert cal.support["refined-1"] == reliability(rows, cal)["all"]["reported"] >= MIN_SUPPORT and cal.vouches("refined-1")
    assert not cal.vouches("refined-2")  # no registration of it was accepted
    cal.support["refined-1"] = MIN_SUPPORT - 1
    assert not cal.vouches("refined-1") and reliability(rows, cal)["all"]["reported"] == 0
    path = tmp_path / "c.json"
    path.write_text(__import__("json").dumps(cal.to_dict()))
    assert Calibration.load(path).support == cal.support
    cal.support = {}  # a file fitted before the counts were recorded: every setting as before
    assert cal.vouches("refined-2")


def test_a_registration_the_side_check_refused_counts_as_reported_failed() -> None:
    rows = _rows(60, np.random.default_rng(2))
    cal = fit_calibration(rows)
    said = reliability(rows, cal)["all"]["reported"]
    accepted = [r for r in rows if cal.p_success(np.array([[float(r[f]) for f in FEATURES]]))[0] >= cal.threshold]
    refused = [dict(r, side_ok=0.0) if r is accepted[0] else r for r in rows]
    assert said > 0 and reliability(refused, cal)["all"]["reported"] == said - 1


def test_a_calibration_fitted_on_refined_rows_scores_only_those(tmp_path) -> None:
    """``fit_on``: the logistic model sees only those settings' rows (its weights equal a
    fit on them alone), scores no other setting (p 0 in ``reliability``, no support), the
    list round-trips; and ``choose_fit_on`` takes it where global rows whose evidence
    points the other way would spoil the shared fit, its counts being ``out_of_fold``'s."""
    from kneereg.calibrate import REFINED, choose_fit_on, out_of_fold

    rng = np.random.default_rng(5)
    refined = [{**r, "silhouette_iou": r["silhouette_iou"] if r["mtre"] < 5 else r["silhouette_iou"] / 3} for r in _rows(60, rng)]
    glob = [{**r, "setting": "global-2", "refined": 0.0, "mtre": 30.0 if r["mtre"] < 5 else 1.0} for r in _rows(120, rng)]
    for i, r in enumerate(refined + glob):
        r["knee"] = f"k{(i // 2) % 6}"  # each knee has right and wrong rows
    cal = fit_calibration(refined + glob, fit_on=REFINED)
    alone = fit_calibration(refined)
    np.testing.assert_allclose(cal.coef, alone.coef)
    assert cal.intercept == pytest.approx(alone.intercept)
    assert cal.scores("refined-1") and not cal.scores("global-2") and not cal.vouches("global-2") and cal.support["global-2"] == 0
    assert reliability(glob, cal)["all"]["p"] == [0.0] * len(glob)
    path = tmp_path / "c.json"
    path.write_text(__import__("json").dumps(cal.to_dict()))
    assert not Calibration.load(path).scores("global-2")
    with pytest.raises(ValueError, match="names no setting"):
        fit_calibration(refined, fit_on=("refined-7",))
    choice, counts = choose_fit_on(refined + glob)
    assert counts["refined"] == out_of_fold(refined + glob, REFINED) and counts["all"] == out_of_fold(refined + glob, None)
    assert choice == REFINED and counts["refined"][0] > counts["all"][0]


def test_a_calibration_vouches_only_for_the_settings_it_names(tmp_path) -> None:
    """``meta["vouches_for"]``: a setting outside it is not vouched for whatever its
    support (no row reported), the list round-trips; the shipped knee calibrations
    vouch for two views only (docs/knee.md)."""
    from kneereg.verify import CALIBRATION_DIR

    rows = _rows(60, np.random.default_rng(2))
    cal = fit_calibration(rows, meta={"vouches_for": ["refined-2"], "vouches_note": "test"})
    assert cal.support["refined-1"] > 0 and not cal.covers("refined-1") and not cal.vouches("refined-1")
    assert reliability(rows, cal)["all"]["reported"] == 0
    path = tmp_path / "c.json"
    path.write_text(__import__("json").dumps(cal.to_dict()))
    assert not Calibration.load(path).vouches("refined-1")
    cal.meta.pop("vouches_for")
    assert cal.vouches("refined-1") and reliability(rows, cal)["all"]["reported"] > 0
    for bone in ("tibia", "patella"):
        knee = Calibration.load(CALIBRATION_DIR / f"{bone}-knee.json")
        assert knee.covers("refined-2") and not knee.covers("refined-1")


def test_fitted_calibration_round_trips_and_separates(tmp_path) -> None:
    rows = _rows(60, np.random.default_rng(2))
    cal = fit_calibration(rows, meta={"model_id": "abc"})
    rel = reliability(rows, cal)["all"]
    assert rel["precision"] == 1.0 and rel["recall"] > 0.9
    path = tmp_path / "c.json"
    path.write_text(__import__("json").dumps(cal.to_dict()))
    back = Calibration.load(path)
    x = np.array([[r[f] for f in FEATURES] for r in rows])
    np.testing.assert_allclose(back.p_success(x), cal.p_success(x))
    assert calibration_for(path, "femur", "abc") is not None
    with pytest.raises(ValueError, match="fitted for model abc"):
        calibration_for(path, "femur", "other")
    bad = cal.to_dict()
    bad["features"] = bad["features"][:-1]
    with pytest.raises(ValueError, match="recalibrate"):
        Calibration.from_dict(bad)


@pytest.fixture(scope="module")
def femur_case():
    from kneereg.register import Registrar, default_model_path

    knee = kneereg.phantom.make_knee(4242, spacing=2.0)
    reg = Registrar(default_model_path("femur"), verification=None)
    ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(3), sod=700.0)
    img = kneereg.render_drr(ct.bone.volume, truth, proj)
    return reg, ct, proj, truth, img


def test_a_near_tie_of_distinct_hypotheses_gets_advice_that_fits_the_views() -> None:
    """Two hypotheses 60 mm apart at nearly equal similarity: one view is told to add a
    second; with two views that advice would be wrong, so the reason says the views do
    not decide."""
    from kneereg.verify import _reason

    feat = {"silhouette_iou": 0.6, "runner_up_mm": 60.0, "hypothesis_gap": 0.001, "min_view_inlier_share": 0.3, "refined": 1.0}
    one = _reason({**feat, "two_views": 0.0}, {"similarity": -1.0}, 0.3)
    two = _reason({**feat, "two_views": 1.0}, {"similarity": -1.0}, 0.3)
    assert "60 mm" in one and one.endswith("add a second view")
    assert "60 mm" in two and "second view" not in two and "views do not decide" in two


def test_features_fall_when_the_pose_is_moved_off_the_truth(femur_case) -> None:
    from dataclasses import replace

    reg, ct, proj, truth, img = femur_case
    out = reg.register([img], [proj], ct)
    assert out.verification is not None and out.p_success is None  # no calibration: components only
    at_truth = replace(out, pose=truth, hypotheses=None)
    shifted = replace(out, pose=kneereg.Pose(truth.R, truth.t + np.array([25.0, 0.0, 0.0])), hypotheses=None)
    f_true = verification_features(at_truth, [proj], ct, [np.eye(4)], reg.solve_options.threshold_px)
    f_off = verification_features(shifted, [proj], ct, [np.eye(4)], reg.solve_options.threshold_px)
    assert f_true["silhouette_iou"] > 0.7 > f_off["silhouette_iou"] + 0.2
    assert f_true["feature_agreement"] > f_off["feature_agreement"]
    assert f_true["inlier_share"] > f_off["inlier_share"]


def test_the_chosen_hypothesis_is_never_its_own_runner_up(femur_case) -> None:
    """A chosen hypothesis whose last passes moved it 30 mm is still the winner (no
    margin); an unchosen one 30 mm away with a 0.05 lower similarity is the runner-up."""
    from dataclasses import replace

    reg, ct, proj, truth, img = femur_case
    out = reg.register([img], [proj], ct)
    pose_ct = kneereg.Pose.from_matrix(truth.matrix @ ct.bone.ct_to_bone)
    far = pose_ct.matrix.copy()
    far[:3, 3] += [30.0, 0.0, 0.0]
    hyp = lambda chosen, sim: {"chosen": chosen, "similarity": sim, "pose_ct": far.tolist()}
    base = replace(out, pose=truth, pose_ct=pose_ct, refinement=None)
    alone = verification_features(replace(base, hypotheses=[hyp(True, 0.9)]), [proj], ct, [np.eye(4)], reg.solve_options.threshold_px)
    rival = verification_features(replace(base, hypotheses=[hyp(True, 0.9), hyp(False, 0.85)]), [proj], ct, [np.eye(4)], reg.solve_options.threshold_px)
    assert alone["runner_up_mm"] == 0.0 and alone["hypothesis_gap"] == pytest.approx(0.2)
    assert rival["runner_up_mm"] == pytest.approx(30.0, abs=0.5) and rival["hypothesis_gap"] == pytest.approx(0.05)


def test_empty_image_is_a_reported_failure(femur_case) -> None:
    reg, ct, proj, _, _ = femur_case
    out = reg.register([np.zeros(proj.shape, np.float32)], [proj], ct)
    assert not out.success and "flat" in out.reason


# -- verdicts of the shipped calibration (kneereg.verify on the shipped femur model) --


@pytest.fixture(scope="module")
def calibrated_case():
    from kneereg.geometry import rotation_matrix
    from kneereg.register import Registrar, default_model_path

    reg = Registrar(default_model_path("femur"), refine=True, refine_volume="attenuation")
    if reg.calibration is None:
        pytest.fail("the shipped femur model has no verification calibration (python/kneereg/assets/verification/femur.json)")
    knee = kneereg.phantom.make_knee(4243, spacing=2.0)
    ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    proj = kneereg.Projector()
    truth = kneereg.sample_training_pose(np.random.default_rng(3), sod=700.0)
    second = kneereg.Pose(truth.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), truth.t)
    imgs = [kneereg.render_drr(ct.bone.volume, p, proj) for p in (truth, second)]
    rel = [(second @ truth.inverse()).matrix]
    good = reg.register(imgs, [proj] * 2, ct, view_poses=rel)
    return reg, knee, ct, proj, truth, imgs, rel, good


def test_a_right_two_view_registration_is_verified(calibrated_case) -> None:
    from kneereg.metrics import pose_errors

    reg, knee, ct, proj, truth, imgs, rel, good = calibrated_case
    assert pose_errors(ct.points, good.pose, truth).mtre < 1.0
    assert good.success and good.p_success >= reg.calibration.threshold
    assert good.std_source.startswith("calibrated") and np.all(np.asarray(good.std_translation_mm) > 0)


def test_verifying_again_reads_and_reports_the_same(calibrated_case) -> None:
    """A second verify (the knee call's joint pass) of the same pose gives the same
    features, p and SDs -- also for a pose without a PnP solve (a flexion start), whose
    SDs are the calibration's defaults: those are neither read back as a depth spread nor
    scaled again as if they were one."""
    from dataclasses import replace

    from kneereg.verify import verify

    reg, knee, ct, proj, truth, imgs, rel, good = calibrated_case
    views = [np.eye(4)] + rel
    for pnp in (True, False):
        out = replace(good, success=True, reason="ok (refined)", p_success=None, std_source="pnp", std_pnp=None,
                      **({} if pnp else {"std_translation_mm": None, "std_rotation_deg": None}))
        seen = []
        for _ in range(2):
            out.success = True
            verify(out, [proj] * 2, ct, views, reg.solve_options.threshold_px, reg.calibration, reg.verify_options, bone_only=True)
            seen.append((dict(out.verification), out.p_success, np.asarray(out.std_translation_mm, float).copy(), np.asarray(out.std_rotation_deg, float).copy()))
        assert seen[0][0] == seen[1][0] and seen[0][1] == seen[1][1], pnp
        np.testing.assert_allclose(seen[1][2], seen[0][2])
        np.testing.assert_allclose(seen[1][3], seen[0][3])
        if not pnp:
            assert seen[1][0]["log_depth_sd"] == 0.0 and out.std_source.startswith("calibrated")


def test_a_setting_the_calibration_does_not_vouch_for_is_reported_unverified(calibrated_case) -> None:
    """The same right two-view registration scored by the shipped calibration limited to
    one-view settings (``meta["vouches_for"]``): p stays high, but success is false with
    a reason naming what the calibration vouches for."""
    from dataclasses import replace

    from kneereg.verify import verify

    reg, knee, ct, proj, truth, imgs, rel, good = calibrated_case
    cal = replace(reg.calibration, meta={**reg.calibration.meta, "vouches_for": ["refined-1"], "vouches_note": "one view only, for this test"})
    out = replace(good, success=True, reason="ok (refined)", p_success=None)
    verify(out, [proj] * 2, ct, [np.eye(4)] + rel, reg.solve_options.threshold_px, cal, reg.verify_options, bone_only=True)
    assert out.p_success >= cal.threshold and out.p_success == pytest.approx(good.p_success)
    assert not out.success and "vouches only for refined-1" in out.reason and "one view only, for this test" in out.reason


def test_a_side_checked_calibration_vouches_only_for_side_checked_registrations(calibrated_case) -> None:
    """A calibration fitted on side-checked rows (``meta["side_checked"]``) assumes the
    other knee's CT was refused before the score: without the side check the same right
    registration is reported unverified, with the reason."""
    from dataclasses import replace

    from kneereg.verify import VerifyOptions, verify

    reg, knee, ct, proj, truth, imgs, rel, good = calibrated_case
    cal = replace(reg.calibration, meta={**reg.calibration.meta, "side_checked": True})
    for check, expect in ((False, False), (True, True)):
        out = replace(good, success=True, reason="ok (refined)", p_success=None)
        verify(out, [proj] * 2, ct, [np.eye(4)] + rel, reg.solve_options.threshold_px, cal, VerifyOptions(check_side=check), bone_only=True)
        assert out.success == expect, out.reason
    out = replace(good, success=True, reason="ok (refined)", p_success=None)
    verify(out, [proj] * 2, ct, [np.eye(4)] + rel, reg.solve_options.threshold_px, cal, VerifyOptions(), bone_only=True)
    assert "--check-side" in out.reason and out.p_success == pytest.approx(good.p_success)


def test_the_side_check_defaults_to_how_the_calibration_was_fitted(tmp_path) -> None:
    """``check_side=None`` (the default, and ``kneereg register`` without the flag) turns
    the side check on exactly when the calibration was fitted on side-checked rows --
    the only registrations it vouches for -- and an explicit value wins."""
    import json

    from kneereg.register import Registrar, default_model_path
    from kneereg.verify import CALIBRATION_DIR

    shipped = json.loads((CALIBRATION_DIR / "femur.json").read_text())
    checked = tmp_path / "femur_side.json"
    checked.write_text(json.dumps({**shipped, "meta": {**shipped["meta"], "side_checked": True}}))
    plain = tmp_path / "femur_plain.json"
    plain.write_text(json.dumps({**shipped, "meta": {k: v for k, v in shipped["meta"].items() if k != "side_checked"}}))
    model = default_model_path("femur")
    assert Registrar(model, verification=checked).verify_options.check_side
    assert not Registrar(model, verification=checked, check_side=False).verify_options.check_side
    assert not Registrar(model, verification=plain).verify_options.check_side
    assert Registrar(model, verification=plain, check_side=True).verify_options.check_side
    assert not Registrar(model, verification=None).verify_options.check_side


def test_a_model_without_a_calibration_never_claims_success(calibrated_case) -> None:
    """The same right registration by a model the calibration was not fitted for (the
    femur model's weights nudged: a fine-tuned model): unverified under "auto", with
    the reason; verification=None keeps the consensus verdict."""
    import copy

    import torch

    from kneereg.register import Registrar

    reg, knee, ct, proj, truth, imgs, rel, good = calibrated_case
    tuned = copy.deepcopy(reg.model)
    with torch.no_grad():
        next(tuned.parameters()).add_(1e-6)
    auto = Registrar(tuned, refine=True, refine_volume="attenuation")
    assert auto.calibration is None and auto.model_id != reg.model_id
    ct2 = auto.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    out = auto.register(imgs, [proj] * 2, ct2, view_poses=rel)
    assert not out.success and "no verification calibration" in out.reason and out.p_success is None
    assert out.pose is not None and out.verification is not None  # the pose and its evidence are still reported
    plain = Registrar(tuned, refine=True, refine_volume="attenuation", verification=None)
    assert plain.register(imgs, [proj] * 2, plain.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur"), view_poses=rel).success


def test_the_same_pose_pushed_40_mm_in_depth_fails(calibrated_case) -> None:
    from dataclasses import replace

    from kneereg.verify import verify

    reg, knee, ct, proj, truth, imgs, rel, good = calibrated_case
    ray = good.pose.t / np.linalg.norm(good.pose.t)
    # as a global solve would return it (no refinement record: the similarity is the
    # refined pose's, not this one's)
    pushed = replace(good, pose=kneereg.Pose(good.pose.R, good.pose.t + 40.0 * ray), success=True, reason="ok", hypotheses=None, refinement=None)
    pushed.pose_ct = kneereg.Pose.from_matrix(pushed.pose.matrix @ ct.bone.ct_to_bone)
    verify(pushed, [proj] * 2, ct, [np.eye(4), *rel], reg.solve_options.threshold_px, reg.calibration, bone_only=True)
    assert not pushed.success and pushed.reason
    if reg.calibration.scores("global-2"):
        assert pushed.p_success < reg.calibration.threshold
    else:  # the shipped femur calibration is fitted on refined registrations only: no p for a global pose
        assert pushed.p_success is None and "registrations only, not global-2" in pushed.reason


def test_noise_a_mirrored_femur_and_another_bone_fail_with_reasons(calibrated_case) -> None:
    from kneereg.data.bone import prepare_bone

    reg, knee, ct, proj, truth, imgs, rel, good = calibrated_case
    noise = reg.register([np.random.default_rng(0).random(proj.shape).astype(np.float32)], [proj], ct)
    assert not noise.success and noise.reason and (noise.p_success is None or noise.p_success < 0.5)
    mirrored = reg.prepare_arrays(knee.hu[::-1].copy(), knee.labels[::-1].copy(), knee.spacing, knee.origin, "femur")
    wrong_side = reg.register(imgs, [proj] * 2, mirrored, view_poses=rel)
    assert not wrong_side.success and wrong_side.reason
    pat = prepare_bone(knee.hu, knee.labels, knee.spacing, knee.origin, "patella", grid_size=32, grid_spacing=1.5, units="hu")
    other_bone = reg.register([kneereg.render_drr(pat.volume, truth, proj)], [proj], ct)
    assert not other_bone.success and other_bone.reason


def test_the_side_check_refuses_the_other_knees_ct_and_keeps_the_right_one(calibrated_case) -> None:
    """Without a calibration (the consensus verdict alone) the other side's femur
    registers "successfully" to these images; the side check registers its mirror --
    the right femur -- which fits better, and refuses it with the reason. The right
    CT's registration passes, its mirror's similarity below its own."""
    from kneereg.register import Registrar, default_model_path

    _, knee, _, proj, _, imgs, _, _ = calibrated_case
    reg = Registrar(default_model_path("femur"), refine=True, refine_volume="attenuation", verification=None, check_side=True)
    right = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    wrong = reg.prepare_arrays(knee.hu[::-1].copy(), knee.labels[::-1].copy(), knee.spacing, knee.origin, "femur")
    assert right.mirror is not None and wrong.mirror is not None
    ok = reg.register(imgs[:1], [proj], right)
    assert ok.success and ok.verification["side_ok"] == 1.0, ok.reason
    assert ok.verification["mirror_similarity"] < ok.verification["side_similarity"] and "side_check_ms" in ok.timings_ms
    other = reg.register(imgs[:1], [proj], wrong)
    assert not other.success and other.reason.startswith("side check failed") and other.verification["side_ok"] == 0.0
    assert other.verification["mirror_similarity"] >= other.verification["side_similarity"]


def test_a_radiograph_of_noise_refined_over_tissue_is_reported_not_raised(calibrated_case) -> None:
    # the refined pose of noise can leave the bone outside the image, where no display
    # map can be estimated: that is a failed registration, not an exception
    from kneereg.register import Registrar, default_model_path

    _, knee, _, proj, _, _, _, _ = calibrated_case
    reg = Registrar(default_model_path("femur"), refine=True, hypotheses=1, spin_deg=())
    ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    for seed in range(3):
        out = reg.register([np.random.default_rng(seed).random(proj.shape).astype(np.float32)], [proj], ct)
        assert not out.success and out.reason


def test_every_shipped_calibration_and_atlas_fits_its_shipped_model() -> None:
    """Each shipped verification calibration names its shipped model's fingerprint and
    each landmark atlas its model's 3-D embedding's, so none is silently unused. (A field
    added to ModelConfig once changed every fingerprint; ``ModelConfig.fingerprint``
    leaves out new fields at their neutral value.)"""
    import json

    from kneereg.landmarks import LandmarkAtlas
    from kneereg.models.model import CorrespondenceModel
    from kneereg.register import default_model_path, embedding_id, model_id
    from kneereg.verify import CALIBRATION_DIR

    files = sorted(CALIBRATION_DIR.glob("*.json"))
    assert files
    for path in files:
        bone = path.stem.removesuffix("-knee")
        model = CorrespondenceModel.load(default_model_path(bone))
        assert json.loads(path.read_text())["meta"]["model_id"] == model_id(model), path.name
    atlases = sorted((CALIBRATION_DIR.parent / "landmarks").glob("*.json"))
    assert atlases
    for path in atlases:
        model = CorrespondenceModel.load(default_model_path(path.stem))
        assert LandmarkAtlas.load(path).embedding_id == embedding_id(model), path.name


def _variants_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("verification_variants", Path(__file__).resolve().parents[1] / "examples" / "verification_variants.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_verification_variants_rewrite_only_what_they_name() -> None:
    """examples/verification_variants.py: ``beyondD`` drops runner-ups within D mm and
    keeps the rest; ``ambT`` is log1p(runner_up * exp(-gap / T)) in place of both; a
    bad name is refused; the calibration module's feature list is left as it was."""
    import kneereg.calibrate as calibrate

    mod = _variants_module()
    rows = [{"has_pose": True, "hypothesis_gap": "0.01", "runner_up_mm": "6.0"},
            {"has_pose": True, "hypothesis_gap": "0.1", "runner_up_mm": "30.0"},
            {"has_pose": False, "hypothesis_gap": "", "runner_up_mm": ""}]
    near, far, none = mod.variant(rows, "beyond10")[0]
    assert (near["hypothesis_gap"], near["runner_up_mm"]) == (0.2, 0.0)
    assert (far["hypothesis_gap"], far["runner_up_mm"]) == ("0.1", "30.0") and none["runner_up_mm"] == ""
    amb_rows, feats, l2 = mod.variant(rows, "amb0.05")
    assert "ambiguity" in feats and "hypothesis_gap" not in feats and "runner_up_mm" not in feats and l2 == 1.0
    assert amb_rows[1]["ambiguity"] == pytest.approx(np.log1p(30.0 * np.exp(-0.1 / 0.05)))
    assert rows[0]["runner_up_mm"] == "6.0"  # the caller's rows are not rewritten
    assert mod.variant(rows, "l2=0.1")[2] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="variant 'nope'"):
        mod.variant(rows, "nope")
    assert calibrate.FEATURES == FEATURES


def test_a_calibration_fitted_on_other_features_scores_them_and_cannot_be_saved(tmp_path) -> None:
    """``fit_calibration(features=)``: fitted on a single separating column the rows of
    which the shipped features know nothing, it scores that column's matrix and refuses
    to be written as a calibration file; ``read_rows`` gives ``has_pose`` as a bool."""
    import csv

    from kneereg.calibrate import _matrix, read_rows

    rows = _rows(60, np.random.default_rng(3))
    for i, r in enumerate(rows):
        r["extra"] = 1.0 if i % 2 == 0 else -1.0  # right rows are the even ones
    cal = fit_calibration(rows, features=("extra",))
    p = cal.p_success(_matrix(rows, ("extra",)))
    assert cal.meta["features"] == ["extra"] and p.shape == (60,)
    assert p[0::2].min() > 0.9 and p[1::2].max() < 0.1
    with pytest.raises(ValueError, match="other features"):
        cal.to_dict()
    path = tmp_path / "rows.csv"
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["knee", "has_pose"])
        w.writeheader()
        w.writerows([{"knee": "a", "has_pose": True}, {"knee": "b", "has_pose": False}])
    assert [r["has_pose"] for r in read_rows(path)] == [True, False]
    assert [r["has_pose"] for r in read_rows([path, str(path)])] == [True, False, True, False]


def test_a_feature_far_outside_the_calibration_cannot_buy_a_confident_p() -> None:
    """Standardised features are clipped to +-Z_CLIP: a closed-form logit, and the
    held-out knee sequence's 60-deg frame (examples/knee_sequence.py), whose tibia was 25
    mm off yet scored p 0.98 because one feature (the depth spread of a hypothesis
    without a PnP solve, 0.59) sat 25 SD outside the knee calibration's rows."""
    from kneereg.verify import Z_CLIP, default_calibration

    f = len(FEATURES)
    cal = Calibration(np.zeros(f), np.ones(f), np.eye(f)[0], 0.0, 0.5)
    assert float(cal.p_success(np.eye(f)[0] * 2.0)) == pytest.approx(1 / (1 + np.exp(-2.0)))
    assert float(cal.p_success(np.eye(f)[0] * 50.0)) == pytest.approx(1 / (1 + np.exp(-Z_CLIP)))
    assert cal.contributions(np.eye(f)[0] * -50.0)[FEATURES[0]] == -Z_CLIP
    frame6 = {"inlier_share": 0.0112, "min_view_inlier_share": 0.0037, "silhouette_iou": 0.2797, "feature_agreement": -0.0449,
              "similarity": 0.2866, "hypothesis_gap": 0.0154, "runner_up_mm": 28.86, "log_depth_sd": 0.5895, "refined": 1.0,
              "two_views": 1.0, "bone_only": 0.0, "similarity_bone_only": 0.0}
    knee = default_calibration("tibia-knee")
    assert knee is not None
    x = np.array([frame6[k] for k in FEATURES])
    p = float(knee.p_success(x))
    assert p < knee.threshold, p  # measured 0.28 (0.98 unclipped)
