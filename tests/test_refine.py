"""Intensity refinement (kneereg.refine) against known true poses.

The image is a DRR rendered at a known pose; every accuracy check compares the refined
pose with that pose (mTRE over the bone's points, closed form), never with another run
of the refinement.
"""

import numpy as np
import pytest

import kneereg
from kneereg import Pose, Projector, Volume, render_drr
from kneereg.geometry import rotation_matrix
from kneereg.refine import RefineResult, bone_contrast, refine_pose
from kneereg.similarity import similarity

PROJ = Projector()  # the paper's detector: 128^2, 1.6 mm, sdd 1000 mm


def _analytic_femur() -> Volume:
    """An asymmetric shaft + two unequal condyles (no symmetry a pose could hide in)."""
    sp = 2.0
    n = (44, 40, 70)
    x, y, z = np.meshgrid(*[(np.arange(k) - (k - 1) / 2) * sp for k in n], indexing="ij")
    shaft = ((x / 14) ** 2 + (y / 12) ** 2 < 1) & (z > -20)
    med = ((x + 16) / 18) ** 2 + ((y + 4) / 20) ** 2 + ((z + 45) / 18) ** 2 < 1
    lat = ((x - 18) / 15) ** 2 + ((y + 2) / 22) ** 2 + ((z + 48) / 16) ** 2 < 1
    d = 0.03 * shaft + 0.035 * (med | lat) + 0.02 * ((x / 8) ** 2 + (y / 6) ** 2 < 1) * (z > 10)
    return Volume(d.astype(np.float32), sp)


@pytest.fixture(scope="module")
def femur() -> Volume:
    try:
        from kneereg.io.ct import hu_to_mu
        from kneereg.phantom import make_knee

        k = make_knee(0, spacing=2.0, soft_tissue=False)
        mu = hu_to_mu(k.hu)
        vol = Volume(np.where(k.labels == 1, mu, 0), k.spacing, k.origin)
    except Exception:  # the phantom package is optional for this test
        vol = _analytic_femur()
    return bone_contrast(vol)


@pytest.fixture(scope="module")
def points(femur):
    return kneereg.sample_points(femur, 1000, seed=1).astype(np.float64)


def _centre(vol: Volume) -> np.ndarray:
    idx = np.argwhere(vol.data > 0)
    w = vol.data[tuple(idx.T)]
    return (vol.origin + idx * vol.spacing).T @ w / w.sum()


def _truth(vol: Volume, azimuth: float) -> Pose:
    base = Pose.canonical_view(azimuth, 0.0)
    return Pose(base.R, np.array([4.0, -6.0, 700.0]) - base.R @ _centre(vol))


def _perturb(T: Pose, c: np.ndarray, deg: float, mm: float, seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    a, d = rng.normal(size=3), rng.normal(size=3)
    R = rotation_matrix(a / np.linalg.norm(a) * np.deg2rad(deg)) @ T.R
    return Pose(R, T.R @ c + T.t + mm * d / np.linalg.norm(d) - R @ c)


def _mtre(points: np.ndarray, a: Pose, b: Pose) -> float:
    return float(np.linalg.norm(a.apply(points) - b.apply(points), axis=1).mean())


def test_recovers_pose_from_5deg_5mm(femur, points):
    truth = _truth(femur, 25.0)
    img = render_drr(femur, truth, PROJ)
    start = _perturb(truth, _centre(femur), 5.0, 5.0, seed=0)
    assert _mtre(points, start, truth) > 4.0
    res = refine_pose(img, femur, start, PROJ)
    assert isinstance(res, RefineResult)
    assert res.success and res.improved, res.reason
    assert res.similarity_after > res.similarity_before
    assert _mtre(points, res.pose, truth) < 1.0
    assert len(res.time_per_level) == 3 and res.iterations == sum(res.iterations_per_level)


@pytest.mark.parametrize("kind", ["ncc", "ncc+gradncc"])
def test_other_similarities_recover_the_pose(femur, points, kind):
    truth = _truth(femur, -40.0)
    img = render_drr(femur, truth, PROJ)
    start = _perturb(truth, _centre(femur), 4.0, 4.0, seed=1)
    res = refine_pose(img, femur, start, PROJ, similarity=kind)
    assert res.success, res.reason
    assert _mtre(points, res.pose, truth) < 1.0


def test_two_views_jointly(femur, points):
    truth = _truth(femur, 0.0)  # bone -> reference (AP) camera
    lateral = _truth(femur, 90.0)
    view = lateral @ truth.inverse()  # reference camera -> lateral camera
    imgs = [render_drr(femur, truth, PROJ), render_drr(femur, lateral, PROJ)]
    start = _perturb(truth, _centre(femur), 5.0, 5.0, seed=2)
    res = refine_pose(imgs, femur, start, [PROJ, PROJ], [np.eye(4), view.matrix])
    assert res.success, res.reason
    assert _mtre(points, res.pose, truth) < 1.0
    # the views' geometry matters: the lateral image given as a second AP view fails
    with pytest.raises(ValueError, match="view_poses"):
        refine_pose(imgs, femur, start, PROJ)


def test_invariant_to_intensity_scale_and_offset(femur, points):
    truth = _truth(femur, 50.0)
    img = render_drr(femur, truth, PROJ)
    start = _perturb(truth, _centre(femur), 5.0, 5.0, seed=3)
    a = refine_pose(img, femur, start, PROJ)
    b = refine_pose(250.0 * img + 1000.0, femur, start, PROJ)
    assert b.success and _mtre(points, b.pose, truth) < 1.0
    assert abs(a.similarity_after - b.similarity_after) < 1e-6
    assert _mtre(points, a.pose, b.pose) < 0.05
    # the similarity itself: closed forms
    rng = np.random.default_rng(0)
    x = rng.normal(size=(32, 32))
    for kind in ("ncc", "gradncc", "ncc+gradncc", "lgradncc"):
        assert similarity(x, 3.0 * x - 7.0, kind) == pytest.approx(1.0, abs=1e-12)
        assert similarity(x, -x, kind) == pytest.approx(-1.0, abs=1e-12)


def test_lgradncc_ignores_a_smooth_gain_field(femur, points):
    """A radiograph's display map and soft tissue scale the bone's contrast differently
    across the image. Closed form: the image is the true DRR times a gain that doubles
    across the field; local gradient NCC must stay near 1 there and find the pose, while
    the global gradient NCC (one gain for the whole image) drops."""
    truth = _truth(femur, 30.0)
    drr = render_drr(femur, truth, PROJ).astype(np.float64)
    h, w = drr.shape
    gain = np.linspace(0.6, 1.4, w)[None, :] * np.linspace(1.3, 0.7, h)[:, None]
    img = drr * gain + 0.2 * drr.max() * np.linspace(0, 1, h)[:, None]  # + a ramp offset
    local = similarity(img, drr, "lgradncc", local_sigma=1.5)
    assert local > 0.999
    assert 1.0 - similarity(img, drr, "gradncc") > 10 * (1.0 - local)
    start = _perturb(truth, _centre(femur), 5.0, 5.0, seed=4)
    res = refine_pose(img, femur, start, PROJ, similarity="lgradncc", local_sigma=(6.0, 3.0, 1.5), max_iters=(20, 12, 12))
    assert res.success, res.reason
    assert _mtre(points, res.pose, truth) < 0.5
    # one window per level, validated
    with pytest.raises(ValueError, match="local_sigma"):
        refine_pose(img, femur, start, PROJ, similarity="lgradncc", local_sigma=(6.0, 3.0))
    with pytest.raises(ValueError, match="local_sigma"):
        similarity(img, drr, "lgradncc", local_sigma=0.0)


def test_no_improvement_falls_back_to_the_start(femur):
    truth = _truth(femur, 10.0)
    img = render_drr(femur, truth, PROJ)
    # at the truth the similarity is already maximal: nothing can improve it
    res = refine_pose(img, femur, truth, PROJ)
    assert not res.success and not res.improved
    assert res.pose is res.initial_pose
    np.testing.assert_array_equal(res.pose.matrix, truth.matrix)
    assert "did not improve" in res.reason


def test_far_start_is_never_a_confident_worse_pose(femur, points):
    truth = _truth(femur, -20.0)
    img = render_drr(femur, truth, PROJ)
    c = _centre(femur)
    for seed in (4, 5):
        start = _perturb(truth, c, 70.0, 50.0, seed=seed)
        res = refine_pose(img, femur, start, PROJ, min_similarity=0.95)
        if res.success:
            assert _mtre(points, res.pose, truth) < 5.0
        else:
            assert res.pose is res.initial_pose and res.reason


def test_fix_depth_keeps_the_centroid_depth(femur, points):
    """Fixed depth: the bone centroid's camera z is exactly the start's on those levels;
    freed on the last level, the clean DRR's depth offset is recovered."""
    truth = _truth(femur, 20.0)
    img = render_drr(femur, truth, PROJ)
    c = _centre(femur)
    start = _perturb(truth, c, 2.0, 2.0, seed=4)
    start = Pose(start.R, start.t + np.array([0.0, 0.0, 4.0]))
    z0 = (start.R @ c + start.t)[2]
    held = refine_pose(img, femur, start, PROJ, fix_depth=True)
    assert held.improved, held.reason
    assert abs((held.refined_pose.R @ c + held.refined_pose.t)[2] - z0) < 1e-6  # rounding over the steps
    assert _mtre(points, held.refined_pose, start) > 0.5  # the other five parameters moved
    freed = refine_pose(img, femur, start, PROJ, fix_depth=(True, True, False))
    assert freed.success, freed.reason
    assert _mtre(points, freed.pose, truth) < 1.0
    with pytest.raises(ValueError, match="fix_depth"):
        refine_pose(img, femur, start, PROJ, fix_depth=(True, False))


@pytest.mark.parametrize("area", [False, True])
def test_area_drr_is_the_images_resampling(femur, area):
    """With ``area_drr`` a coarse level's DRR is the full-resolution DRR area-averaged
    like the image, so at the true pose the coarse similarity is exactly 1; one ray
    per coarse pixel gives a (slightly) different image."""
    truth = _truth(femur, 10.0)
    img = render_drr(femur, truth, PROJ)
    res = refine_pose(img, femur, truth, PROJ, levels=(0.25,), max_iters=1, blur=0.0, area_drr=area)
    at_truth = res.history[0]
    if area:
        assert at_truth == pytest.approx(1.0, abs=1e-9)
    else:
        assert at_truth < 1.0 - 1e-4


def test_bad_input(femur):
    truth = _truth(femur, 0.0)
    img = render_drr(femur, truth, PROJ)
    with pytest.raises(ValueError, match="differs from its projector"):
        refine_pose(img[:100], femur, truth, PROJ)
    with pytest.raises(ValueError, match="flat"):
        refine_pose(np.full_like(img, 3.0), femur, truth, PROJ)
    with pytest.raises(ValueError, match="NaN"):
        refine_pose(np.where(img > 0.5 * img.max(), np.nan, img), femur, truth, PROJ)
    with pytest.raises(ValueError, match="no bone"):
        refine_pose(img, Volume(np.zeros((4, 4, 4), np.float32)), truth, PROJ)
    with pytest.raises(ValueError, match="similarity"):
        refine_pose(img, femur, truth, PROJ, similarity="mi")
    # a start that puts the bone outside the image: no refinement, a reason
    away = Pose(truth.R, truth.t + np.array([400.0, 0.0, 0.0]))
    res = refine_pose(img, femur, away, PROJ)
    assert not res.success and "outside" in res.reason and res.pose is res.initial_pose
    behind = Pose(truth.R, truth.t * np.array([1, 1, -1]))
    assert not refine_pose(img, femur, behind, PROJ).success
    # beyond the detector a pinhole still projects the bone onto it: no X-ray passes there
    beyond = Pose(truth.R, truth.t + np.array([0.0, 0.0, PROJ.sdd]))
    res = refine_pose(img, femur, beyond, PROJ)
    assert not res.success and "outside" in res.reason


def test_batched_gaussian_equals_scipy():
    """The OpenCV batch filter the similarities use is scipy's ``gaussian_filter`` (edges
    replicated, 4-sigma kernel) on every image, including batches above OpenCV's
    128-channel limit."""
    from scipy import ndimage

    from kneereg.similarity import _gauss

    rng = np.random.default_rng(3)
    for b, sigma in ((1, 0.5), (3, 1.5), (600, 2.0)):
        x = rng.normal(size=(b, 21, 34))
        np.testing.assert_allclose(_gauss(x, sigma), ndimage.gaussian_filter(x, (0, sigma, sigma), mode="nearest"), atol=1e-12)


def test_compiled_features_give_the_reference_similarity(femur):
    """The refinement's features (the compiled core's fused float32 kernel) give every
    similarity within 1e-5 of the float64 numpy reference's on a DRR against a noisy,
    blurred, gamma-mapped one and a moved pose's, with and without the detector blur
    (of counts or of line integrals); flat images are still flagged, not NaN."""
    from kneereg.similarity import SIMILARITIES, _Features

    truth = _truth(femur, 0.0)
    rng = np.random.default_rng(5)
    img = render_drr(femur, truth, PROJ)
    moved = render_drr(femur, Pose.from_axis_angle([0.02, -0.01, 0.03], [1.5, -2.0, 3.0]) @ truth, PROJ)
    target = np.clip(img / img.max() + rng.normal(0, 0.02, img.shape), 0, None) ** 0.6
    mask = img > 0.05 * img.max()
    for kind in SIMILARITIES:
        for blur, sigma, psf, counts in ((1.0, 6.0, 0.0, True), (0.5, 1.5, 0.0, True), (0.5, 1.5, 1.2, True), (0.0, 3.0, 2.0, False)):
            sims = []
            for compiled in (False, True):
                f = _Features(kind, mask, blur, 1.0, sigma, compiled=compiled)
                zt, _ = f(target[None])
                z, ok = f(np.stack([img, moved]), psf=psf, psf_counts=counts)
                assert ok.all() and np.isfinite(z).all()
                sims.append(z @ zt[0])
            np.testing.assert_allclose(sims[1], sims[0], atol=1e-5, err_msg=f"{kind} {blur} {sigma} {psf} {counts}")
            if psf > 0:  # the blur changed the similarity by more than the tolerance
                assert np.abs(sims[0] - _Features(kind, mask, blur, 1.0, sigma)(np.stack([img, moved]))[0] @ zt[0]).max() > 1e-3
    z, ok = _Features("lgradncc", mask, 0.5, 1.0, 1.5, compiled=True)(np.zeros((2, *img.shape)))
    assert not ok.any() and np.isfinite(z).all()


def test_the_features_read_the_image_only_within_their_reach(femur):
    """A DRR rendered only within ``_Features.reach`` of the mask gives the full DRR's
    features bit for bit (detector blur, blur, gradient, local window); one pixel less
    does not -- so the refinement's masked renders change nothing, and save the rest."""
    from kneereg.refine import _reach_mask
    from kneereg.similarity import SIMILARITIES, _Features

    truth = _truth(femur, 0.3)
    img = render_drr(femur, truth, PROJ)
    roi = img > 0.3 * img.max()
    rng = np.random.default_rng(2)
    for kind in SIMILARITIES:
        for blur, sigma, psf in ((1.0, 6.0, 0.0), (0.5, 1.5, 1.0), (0.0, 3.0, 0.5)):
            f = _Features(kind, roi, blur, 1.0, sigma, compiled=True)
            r = f.reach(psf)
            want, _ = f(img[None], psf=psf)
            near = _reach_mask(roi, r)
            assert near is not None and near.mean() < 0.9
            got, _ = f(render_drr(femur, truth, PROJ, mask=near)[None], psf=psf)
            np.testing.assert_array_equal(got, want, err_msg=f"{kind} {blur} {sigma} {psf}")
            # an image with no zeros outside the bone: the reach is exact and tight
            noisy = img + rng.random(img.shape)
            want, _ = f(noisy[None], psf=psf)
            got, _ = f(np.where(near, noisy, 0.0)[None], psf=psf)
            np.testing.assert_array_equal(got, want, err_msg=f"{kind} {blur} {sigma} {psf}")
    # each term of the reach counts: one filter at a time, a pixel less changes the
    # features (chained, the far tails' product is below float32's resolution)
    for kind, blur, sigma, psf, r in (("ncc", 1.0, 0.0, 0.0, 4), ("ncc", 0.0, 0.0, 1.0, 4), ("gradncc", 0.0, 0.0, 0.0, 1), ("lgradncc", 0.0, 3.0, 0.0, 13)):
        f = _Features(kind, roi, blur, 1.0, sigma, compiled=True) if sigma else _Features(kind, roi, blur, 1.0, compiled=True)
        assert f.reach(psf) == r
        want, _ = f(noisy[None], psf=psf)
        got, _ = f(np.where(_reach_mask(roi, r), noisy, 0.0)[None], psf=psf)
        short, _ = f(np.where(_reach_mask(roi, r - 1), noisy, 0.0)[None], psf=psf)
        np.testing.assert_array_equal(got, want)
        assert not np.array_equal(short, want), f"{kind} {blur} {sigma} {psf}: reach {r} is not tight"


def test_masked_renders_leave_the_refinement_unchanged(femur, points, monkeypatch):
    """refine_pose renders only the pixels that reach its features; with every pixel
    rendered instead it takes the same path to the same pose."""
    import kneereg.refine as refine

    truth = _truth(femur, 0.0)
    img = render_drr(femur, truth, PROJ)
    start = _perturb(truth, _centre(femur), 4.0, 4.0, seed=3)
    runs = []
    for masked in (True, False):
        if not masked:
            monkeypatch.setattr(refine, "_reach_mask", lambda roi, reach: None)
        for jac in ("central", "analytic"):
            r = refine_pose(img, femur, start, PROJ, psf_px=1.0, jacobian=jac)
            runs.append((r.pose.matrix, r.similarity_after, r.history))
    for a, b in zip(runs[:2], runs[2:]):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1] and a[2] == b[2]
    assert _mtre(points, Pose.from_matrix(runs[0][0]), truth) < min(1.5, 0.2 * _mtre(points, start, truth))  # (the DRR has no blur: psf_px=1 costs some depth)


def test_compiled_features_reject_bad_input_by_name():
    """``_core.similarity_features`` raises ValueError naming the argument and what it expected."""
    from kneereg import _core

    imgs, mask = np.zeros((2, 8, 9)), np.ones((8, 9), dtype=bool)
    for args, msg in (((imgs[0], mask, ["gx"], [1.0]), "images: expected shape"),
                      ((imgs, mask[:, :4], ["gx"], [1.0]), "mask: expected shape"),
                      ((imgs, mask, ["gz"], [1.0]), "kinds: expected 'i', 'gx' or 'gy'"),
                      ((imgs, mask, ["gx", "gy"], [1.0]), "weights: expected shape one per kind"),
                      ((imgs, np.zeros_like(mask), ["gx"], [1.0]), "mask: expected at least one pixel"),
                      ((imgs, mask, ["gx"], [1.0], -1.0), "blur: expected a finite value >= 0")):
        with pytest.raises(ValueError, match=msg):
            _core.similarity_features(*args)


def test_tissue_context_is_the_ct_without_the_other_bones():
    """``tissue_context + bone_contrast(bone)`` is, on the bone's box, the CT's
    attenuation with every other bone replaced by water (closed form); the bone's own
    voxels the crop dropped keep their attenuation."""
    from kneereg.data.bone import prepare_bone, tissue_context
    from kneereg.io.ct import MU_WATER, hu_to_mu
    from kneereg.phantom import make_knee

    k = make_knee(1, spacing=3.0)
    sample = prepare_bone(k.hu, k.labels, k.spacing, k.origin, "femur")
    ctx = tissue_context(k.hu, k.labels, k.spacing, k.origin, sample, margin_mm=12.0)
    assert np.allclose(ctx.spacing, sample.volume.spacing)
    off = (sample.volume.origin - ctx.origin) / ctx.spacing
    np.testing.assert_allclose(off, np.round(off), atol=1e-6)
    assert (np.round(off) > 0).all()  # the margin grew the box
    # the expected volume, straight from the CT arrays
    mu = hu_to_mu(k.hu)
    expected = np.where(np.isin(k.labels, [2, 3, 4]), np.float32(MU_WATER), mu)
    centroid = -sample.ct_to_bone[:3, 3]
    lo = np.round((sample.volume.origin + centroid - k.origin) / k.spacing).astype(int)
    sl = tuple(slice(a, a + n) for a, n in zip(lo, sample.volume.shape))
    o = np.round(off).astype(int)
    inner = tuple(slice(a, a + n) for a, n in zip(o, sample.volume.shape))
    model = ctx.data[inner] + bone_contrast(sample.volume).data
    femur = sample.volume.data > 0
    # bone voxels: their attenuation (marrow below water's is the contrast volume's 0, i.e. water)
    np.testing.assert_allclose(model[femur], np.maximum(expected[sl][femur], MU_WATER), atol=1e-6)
    # elsewhere the CT, except the femur's voxels the prepared crop dropped (past the
    # model's box), which keep their attenuation: they move with the bone
    np.testing.assert_allclose(model[~femur], expected[sl][~femur], atol=1e-6)
    with pytest.raises(ValueError, match="margin_mm"):
        tissue_context(k.hu, k.labels, k.spacing, k.origin, sample, margin_mm=-1.0)
    # towards coarser voxels: block means over the same field
    c2 = tissue_context(k.hu, k.labels, k.spacing, k.origin, sample, margin_mm=12.0, voxel_mm=6.0)
    assert np.allclose(c2.spacing, 6.0) and np.allclose(c2.data.sum() * 8, ctx.data.sum(), rtol=1e-5)


def test_a_bones_group_mates_keep_their_attenuation_in_its_context():
    """``group_mates``: the fibula moves with the tibia and the tibia with the fibula,
    the femur and the patella with nothing; ``tissue_context(rigid_with=)`` keeps those
    bones' CT attenuation where they would be water, and changes nothing else."""
    from kneereg.data.bone import BONES, _context_arrays, group_mates, prepare_bone, tissue_context
    from kneereg.io.ct import MU_WATER
    from kneereg.phantom import make_knee

    assert group_mates([BONES["tibia"]]) == (BONES["fibula"],) and group_mates([BONES["fibula"]]) == (BONES["tibia"],)
    assert group_mates([BONES["femur"]]) == () and group_mates([BONES["patella"]]) == ()
    assert group_mates([7], {"tibia": 7, "fibula": 9, "femur": 1}) == (9,)
    k = make_knee(1, spacing=3.0)
    sample = prepare_bone(k.hu, k.labels, k.spacing, k.origin, "tibia")
    args = (k.hu, k.labels, k.spacing, k.origin, sample)
    plain = tissue_context(*args, voxel_mm=None)
    mates = tissue_context(*args, voxel_mm=None, rigid_with=group_mates(sample.labels))
    mu, lab, _, org = _context_arrays(*args, margin_mm=50.0, units="hu")
    np.testing.assert_allclose(mates.origin, org)
    fib = lab == BONES["fibula"]
    assert fib.sum() > 10
    np.testing.assert_allclose(mates.data - plain.data, np.where(fib, mu - MU_WATER, 0.0), atol=1e-6)
    # the registrar: by default the tibia's prepared context holds the fibula; off, it does not
    from kneereg.register import Registrar, default_model_path

    ctx = {m: Registrar(default_model_path("tibia"), refine=True, group_mates=m, context_voxel_mm=None).prepare_arrays(k.hu, k.labels, k.spacing, k.origin, "tibia").context
           for m in (True, False)}
    assert Registrar(default_model_path("tibia")).schedule_options.group_mates
    np.testing.assert_allclose(ctx[True].data - ctx[False].data, np.where(fib, mu - MU_WATER, 0.0), atol=1e-6)


def _bone_in_tissue() -> tuple[Volume, Volume]:
    """An asymmetric bone inside a block of soft tissue with an oblique fat layer and
    a skin edge (the tissue as a context on the bone's lattice)."""
    sp = 2.0
    n = (60, 56, 80)
    x, y, z = np.meshgrid(*[(np.arange(k) - (k - 1) / 2) * sp for k in n], indexing="ij")
    bone = (((x / 12) ** 2 + (y / 10) ** 2 < 1) & (z > -30)) | ((((x + 6) / 16) ** 2 + (y / 14) ** 2 + ((z + 40) / 14) ** 2) < 1)
    body = (x / 52) ** 2 + (y / 48) ** 2 < 1
    tissue = np.where(body, np.where(x + 0.5 * z > 20, 0.017, 0.021), 0.0)
    tissue = np.where(bone, 0.0, tissue).astype(np.float32)
    bone_v = 0.012 * bone.astype(np.float32)  # the bone's contrast over tissue
    ctx = Volume(tissue + 0.02 * bone.astype(np.float32), sp)  # tissue, bone voxels as water
    return Volume(bone_v, sp), ctx


def test_context_refinement_recovers_the_pose():
    from kneereg import volume_cache

    bone, ctx = _bone_in_tissue()
    pts = kneereg.sample_points(bone, 500, seed=0).astype(np.float64)
    full = Volume(bone.data + ctx.data, 2.0)
    truth = _truth(bone, 30.0)
    img = render_drr(full, truth, PROJ)
    start = _perturb(truth, _centre(bone), 3.0, 3.0, seed=5)
    volume_cache.clear()
    res = refine_pose(img, bone, start, PROJ, context=ctx, similarity="lgradncc", local_sigma=(6.0, 3.0, 1.5), max_iters=(20, 12, 12))
    # the second call reuses the derived volumes (crop, merge, pyramid): the same result, bit for bit
    assert len(volume_cache._items) >= 3
    again = refine_pose(img, bone, start, PROJ, context=ctx, similarity="lgradncc", local_sigma=(6.0, 3.0, 1.5), max_iters=(20, 12, 12))
    np.testing.assert_array_equal(again.pose.matrix, res.pose.matrix)
    assert res.success, res.reason
    assert _mtre(pts, res.pose, truth) < 0.5
    # without the tissue the oblique fat layer and the skin pull the bone away (measured 20 mm)
    alone = refine_pose(img, bone, start, PROJ, similarity="lgradncc", local_sigma=(6.0, 3.0, 1.5), max_iters=(20, 12, 12))
    assert _mtre(pts, alone.pose, truth) > 2.0
    # a context on coarser voxels is rendered separately and summed: an image of the
    # bone over that context is explained as well
    c2 = ctx.block_mean(2)
    img2 = np.asarray(render_drr(bone, truth, PROJ)) + np.asarray(render_drr(c2, truth, PROJ))
    coarse = refine_pose(img2, bone, start, PROJ, context=c2, similarity="lgradncc", local_sigma=(6.0, 3.0, 1.5), max_iters=(20, 12, 12))
    assert coarse.success and _mtre(pts, coarse.pose, truth) < 1.0  # in-plane exact; depth converges slowest (measured 0.6 mm)
    with pytest.raises(ValueError, match="context"):
        refine_pose(img, bone, start, PROJ, context=np.zeros((4, 4, 4)))
    with pytest.raises(ValueError, match="NaN"):
        refine_pose(img, bone, start, PROJ, context=Volume(np.full((4, 4, 4), np.nan, np.float32), 2.0))


def test_coarser_pyramid_voxels_keep_the_pose():
    """``pyramid_voxel=1``: the coarse levels render voxels up to one ray spacing at the
    bone (here the 32^2 level's 4.5 mm rays get 4 mm blocks of the 2 mm volume, where
    the default's half-spacing rule keeps 2 mm), and the finest level, whose rays are
    under 2 mm apart, keeps the CT's voxels: the same pose is recovered."""
    from kneereg import volume_cache

    bone, ctx = _bone_in_tissue()
    pts = kneereg.sample_points(bone, 500, seed=0).astype(np.float64)
    truth = _truth(bone, 30.0)
    img = render_drr(Volume(bone.data + ctx.data, 2.0), truth, PROJ)
    start = _perturb(truth, _centre(bone), 3.0, 3.0, seed=5)
    kw = dict(context=ctx, similarity="lgradncc", local_sigma=(6.0, 3.0, 1.5), max_iters=(20, 12, 12))

    def blocks() -> set:
        return {k[0][1] for k in volume_cache._items if isinstance(k[0], tuple) and k[0][0] == "block_mean"}

    volume_cache.clear()
    default = refine_pose(img, bone, start, PROJ, **kw)
    assert blocks() == set()
    volume_cache.clear()
    coarse = refine_pose(img, bone, start, PROJ, pyramid_voxel=1.0, **kw)
    assert blocks() == {2}
    assert default.success and coarse.success, (default.reason, coarse.reason)
    assert _mtre(pts, coarse.pose, truth) < 0.5 and _mtre(pts, default.pose, truth) < 0.5
    for bad in (0.0, -1.0, 3.0, True, "1"):
        with pytest.raises(ValueError, match="pyramid_voxel"):
            refine_pose(img, bone, start, PROJ, pyramid_voxel=bad, **kw)


def _detector_blur(L: np.ndarray, sigma: float) -> np.ndarray:
    """The detector's blur of an attenuation image: blur the counts, take the log again."""
    from scipy import ndimage

    return -np.log(ndimage.gaussian_filter(np.exp(-np.asarray(L, dtype=np.float64)), sigma, mode="nearest"))


def test_psf_models_the_detector_blur():
    """With ``psf_px`` the DRR is blurred like the detector blurs the image (photon
    counts, not line integrals): at the true pose the finest level's DRR *is* the
    image (similarity 1), and the refinement converges on it."""
    bone, ctx = _bone_in_tissue()
    pts = kneereg.sample_points(bone, 500, seed=0).astype(np.float64)
    full = Volume(bone.data + ctx.data, 2.0)
    truth = _truth(bone, 30.0)
    img = _detector_blur(render_drr(full, truth, PROJ), 2.0)
    opts = dict(context=ctx, similarity="lgradncc", levels=(1.0,), max_iters=1, blur=0.0, local_sigma=1.5)
    # 1 to float32 rounding: the refinement blurs its DRRs in float32, the image was blurred in float64
    assert refine_pose(img, bone, truth, PROJ, psf_px=2.0, **opts).history[0] == pytest.approx(1.0, abs=1e-6)
    assert refine_pose(img, bone, truth, PROJ, psf_px=2.0, psf_counts=False, **opts).history[0] < 1.0 - 1e-4
    assert refine_pose(img, bone, truth, PROJ, **opts).history[0] < 1.0 - 1e-3
    start = _perturb(truth, _centre(bone), 2.0, 2.0, seed=7)
    res = refine_pose(img, bone, start, PROJ, context=ctx, psf_px=2.0, similarity="lgradncc", local_sigma=(6.0, 3.0, 1.5), max_iters=(20, 12, 20))
    assert res.success and _mtre(pts, res.pose, truth) < 0.3
    for bad in (-1.0, np.nan):
        with pytest.raises(ValueError, match="psf_px"):
            refine_pose(img, bone, start, PROJ, psf_px=bad)


def test_fine_level_converges_to_the_exact_pose():
    """Near the optimum the fine level's secant Jacobian (one-footprint differences)
    underestimates the sharp valley: steps get tiny while still removing most of the
    cost. The LM then shortens its difference step instead of stopping; on a noise-free
    image it reaches the exact pose (stopping on step size alone left 0.1-0.8 mm)."""
    bone, ctx = _bone_in_tissue()
    pts = kneereg.sample_points(bone, 500, seed=0).astype(np.float64)
    full = Volume(bone.data + ctx.data, 2.0)
    for az, seed in ((30.0, 0), (60.0, 1)):
        truth = _truth(bone, az)
        img = render_drr(full, truth, PROJ)
        start = _perturb(truth, _centre(bone), 0.5, 0.5, seed=seed)
        res = refine_pose(img, bone, start, PROJ, context=ctx, similarity="lgradncc", levels=(1.0,), max_iters=30, blur=0.5, local_sigma=1.5)
        assert res.success and _mtre(pts, res.pose, truth) < 0.05, (az, _mtre(pts, res.pose, truth))


def test_display_gamma_is_estimated_and_undone():
    """A radiograph shown as ``(L / L_max) ** gamma``: the estimate at the true pose is
    the grid's gamma, and :func:`linearize_display` gives back ``L / L_max`` exactly."""
    from kneereg.display import GAMMA_GRID, estimate_display_gamma, linearize_display

    bone, ctx = _bone_in_tissue()
    full = Volume(bone.data + ctx.data, 2.0)
    truth = _truth(bone, 20.0)
    L = np.asarray(render_drr(full, truth, PROJ), dtype=np.float64)
    for gamma in (GAMMA_GRID[10], GAMMA_GRID[24], GAMMA_GRID[33]):  # 0.50, 1.0, 1.59
        shown = (L / L.max()) ** gamma
        assert estimate_display_gamma(shown, bone, truth, PROJ, context=ctx) == pytest.approx(gamma)
        np.testing.assert_allclose(linearize_display(shown, gamma), L / L.max(), atol=1e-9)
    # at a refined pose (0.5 mm / 0.5 deg off) the map is still within two grid steps;
    # the misfit grows with the pose error (3 mm: up to 1.6x), hence the registrar
    # estimates it after refining
    for seed in range(3):
        near = _perturb(truth, _centre(bone), 0.5, 0.5, seed=seed)
        est = estimate_display_gamma((L / L.max()) ** 0.6, bone, near, PROJ, context=ctx)
        assert abs(np.log(est / 0.6)) < 0.12, est
    with pytest.raises(ValueError, match="flat"):
        estimate_display_gamma(np.ones_like(L), bone, truth, PROJ, context=ctx)
    with pytest.raises(ValueError, match="gamma"):
        linearize_display(L, 0.0)
    with pytest.raises(ValueError, match="differs from its projector"):
        estimate_display_gamma(L[:50], bone, truth, PROJ)


def test_other_bones_complete_the_ct():
    """``tissue_context + bone_contrast(bone) + sum(other_bones)`` is the CT on the
    context's box: every voxel's attenuation, bone voxels floored at water (closed
    form); the tibia and fibula form one rigid group and the bone itself is not one."""
    from kneereg.data.bone import other_bones, prepare_bone, tissue_context
    from kneereg.io.ct import MU_WATER, hu_to_mu
    from kneereg.phantom import make_knee

    k = make_knee(1, spacing=3.0)
    sample = prepare_bone(k.hu, k.labels, k.spacing, k.origin, "femur")
    ctx = tissue_context(k.hu, k.labels, k.spacing, k.origin, sample, margin_mm=30.0, voxel_mm=None)
    others = other_bones(k.hu, k.labels, k.spacing, k.origin, sample, margin_mm=30.0)
    assert [n for n, _ in others] == ["tibia+fibula", "patella"]
    for _, v in others:
        assert v.shape == ctx.shape and np.allclose(v.origin, ctx.origin) and (v.data >= 0).all()
    o = np.round((sample.volume.origin - ctx.origin) / ctx.spacing).astype(int)
    total = ctx.data + sum(v.data for _, v in others)
    total[tuple(slice(a, a + n) for a, n in zip(o, sample.volume.shape))] += bone_contrast(sample.volume).data
    centroid = -sample.ct_to_bone[:3, 3]
    lo = np.round((ctx.origin + centroid - k.origin) / k.spacing).astype(int)
    sl = tuple(slice(a, a + n) for a, n in zip(lo, ctx.shape))
    mu, lab = hu_to_mu(k.hu)[sl], k.labels[sl]
    expected = np.where(lab > 0, np.maximum(mu, MU_WATER), mu)
    beyond = lab == 1  # the femur past its prepared crop keeps its attenuation in the context
    beyond[tuple(slice(a, a + n) for a, n in zip(o, sample.volume.shape))] &= sample.volume.data == 0
    assert beyond.any()  # this femur's shaft is longer than the model's box
    expected[beyond] = mu[beyond]
    np.testing.assert_allclose(total, expected, atol=1e-6)
    # a user's label map without a patella: that group is skipped, not an error
    names = [n for n, _ in other_bones(k.hu, k.labels, k.spacing, k.origin, sample, label_values={"femur": 1, "tibia": 2, "fibula": 3})]
    assert names == ["tibia+fibula"]


def test_fixed_volumes_join_every_drr():
    """Attenuation that does not move with the bone (another bone at its own pose),
    given as ``fixed``, is added to every DRR: the image is then reproduced exactly at
    the truth (similarity 1) and the refinement recovers the pose; without it the
    other bone is unexplained structure."""
    bone, _ = _bone_in_tissue()
    pts = kneereg.sample_points(bone, 500, seed=0).astype(np.float64)
    other = Volume(np.ascontiguousarray(bone.data[::-1, :, ::-1]) * 1.5, 2.0, bone.origin + np.array([24.0, 0.0, -70.0]))  # a second bone below
    truth = _truth(bone, 30.0)
    P = truth @ Pose.from_axis_angle(np.radians([0.0, 10.0, 0.0]), [0.0, 0.0, 0.0])  # its own pose
    img = render_drr(bone, truth, PROJ) + render_drr(other, P, PROJ)
    opts = dict(similarity="ncc", levels=(1.0,), max_iters=0, blur=0.0)
    at_truth = refine_pose(img, bone, truth, PROJ, fixed=[(other, P)], **opts)
    assert at_truth.similarity_before > 1.0 - 1e-9
    assert refine_pose(img, bone, truth, PROJ, **opts).similarity_before < 0.99
    start = _perturb(truth, _centre(bone), 2.0, 2.0, seed=3)
    res = refine_pose(img, bone, start, PROJ, fixed=[(other, P)], similarity="ncc", max_iters=(20, 12, 20))
    assert res.success and _mtre(pts, res.pose, truth) < 0.1, _mtre(pts, res.pose, truth)
    alone = refine_pose(img, bone, start, PROJ, similarity="ncc", max_iters=(20, 12, 20))
    assert _mtre(pts, alone.pose, truth) > 1.0  # the unexplained bone pulls the intensity NCC away
    with pytest.raises(ValueError, match=r"fixed\[0\]"):
        refine_pose(img, bone, start, PROJ, fixed=[other])


def test_level_range_and_baseline():
    """``level_range`` runs part of the pyramid (similarities on its last level);
    ``baseline_pose`` is what the result must beat and falls back to."""
    bone, _ = _bone_in_tissue()
    truth = _truth(bone, 30.0)
    img = render_drr(bone, truth, PROJ)
    start = _perturb(truth, _centre(bone), 2.0, 2.0, seed=4)
    coarse = refine_pose(img, bone, start, PROJ, level_range=(0, 2))
    assert coarse.levels == (0.25, 0.5) and len(coarse.iterations_per_level) == 2 and coarse.success
    fine = refine_pose(img, bone, coarse.pose, PROJ, level_range=(2, 3), baseline_pose=start)
    assert fine.levels == (1.0,) and fine.success and fine.similarity_after > fine.similarity_before
    # no iteration cannot beat the truth as baseline: the baseline comes back
    back = refine_pose(img, bone, start, PROJ, max_iters=0, baseline_pose=truth)
    assert not back.success and "baseline" in back.reason and np.allclose(back.pose.matrix, truth.matrix)
    for bad in ((2, 2), (0, 4), (-1, 1)):
        with pytest.raises(ValueError, match="level_range"):
            refine_pose(img, bone, start, PROJ, level_range=bad)


def test_restarts_turn_about_each_camera_axis_through_the_centroid(femur, points):
    """A start turned 3 deg about the camera's x axis through the bone centroid is undone
    exactly by one round of +-3 deg restarts with no LM step at all (max_iters=0). Turned
    about x, then y: one round undoes one turn; the second undoes the other up to the
    turns' commutator (second order: 3 deg x 3 deg = 0.16 deg)."""
    truth = _truth(femur, 20.0)
    img = render_drr(femur, truth, PROJ)
    c = truth.R @ _centre(femur) + truth.t

    def turned(*axes: int) -> Pose:
        R = truth.R
        for k in axes:
            R = rotation_matrix(np.deg2rad(-3.0) * np.eye(3)[k]) @ R
        return Pose(R, c - R @ _centre(femur))

    kw = dict(levels=(1.0,), max_iters=0, blur=0.5, restarts_deg=3.0)
    x = refine_pose(img, femur, turned(0), PROJ, restart_rounds=1, **kw)
    assert x.success and _mtre(points, x.pose, truth) < 1e-6
    start = turned(0, 1)
    assert _mtre(points, start, truth) > 1.5
    one = refine_pose(img, femur, start, PROJ, restart_rounds=1, **kw)
    two = refine_pose(img, femur, start, PROJ, restart_rounds=2, **kw)
    assert 0.5 < _mtre(points, one.pose, truth) < _mtre(points, start, truth)
    assert truth.rotation_error_deg(two.pose) < 0.2 and _mtre(points, two.pose, truth) < 0.15
    off = refine_pose(img, femur, start, PROJ, **{**kw, "restarts_deg": 0.0})
    assert not off.success  # no LM step, no restart: nothing moved
    for bad in (-1.0, float("nan"), 45.0):
        with pytest.raises(ValueError, match="restarts_deg"):
            refine_pose(img, femur, start, PROJ, restarts_deg=bad)
    with pytest.raises(ValueError, match="restart_rounds"):
        refine_pose(img, femur, start, PROJ, restarts_deg=1.0, restart_rounds=-1)
