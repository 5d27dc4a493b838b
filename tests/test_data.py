"""Bone preparation, the DRR training stream and domain randomisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kneereg.data import (
    AugmentConfig,
    DataConfig,
    DrrDataset,
    augment_image,
    collate,
    prepare_bone,
    prepare_bone_from_files,
    prepare_patients,
)
from kneereg.data.patients import build_patient, PatientSpec


# ----------------------------------------------------------------------------- bone preparation


def test_prepare_bone_recentres_and_resamples_a_linear_field() -> None:
    """mu = a . x + c on a labelled box: the prepared frame puts the label's centroid at
    0, and the grid holds a . (x + centroid) + c at its voxel centres (trilinear is
    exact for a linear field away from the mask boundary)."""
    shape, sp = (30, 26, 40), np.array([1.0, 1.25, 0.8])
    org = np.array([5.0, -7.0, 12.0])
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1)
    x = org + idx * sp  # (I, J, K, 3) CT mm
    a, c = np.array([1e-4, -2e-4, 3e-4]), 0.02
    mu = (x @ a + c).astype(np.float32)
    labels = np.zeros(shape, np.uint8)
    labels[4:26, 3:23, 5:35] = 2  # tibia
    bone = prepare_bone(mu, labels, sp, org, "tibia", grid_size=16, grid_spacing=1.5, units="mu", antialias=False)
    want_centroid = org + np.array([14.5, 12.5, 19.5]) * sp
    np.testing.assert_allclose(bone.centroid_ct, want_centroid, atol=1e-9)
    np.testing.assert_allclose(bone.ct_to_bone[:3, 3], -want_centroid)
    assert bone.name == "tibia" and bone.labels == (2,)
    # the native copy: same values, masked, placed in the prepared frame
    v = bone.volume
    first = v.origin + bone.centroid_ct  # CT position of the crop's voxel 0
    np.testing.assert_allclose(v.data[0, 0, 0], first @ a + c if bone.label_map[0, 0, 0] else 0.0, atol=1e-7)
    # grid voxel centres well inside the labelled box carry the linear field
    g = bone.grid_size
    gx = bone.grid_origin + np.arange(g) * bone.grid_spacing
    G = np.stack(np.meshgrid(gx, gx, gx, indexing="ij"), -1) + want_centroid  # (G, G, G, 3) CT mm
    lo = org + np.array([4, 3, 5]) * sp + sp  # one voxel inside the box
    hi = org + np.array([25, 22, 34]) * sp - sp
    inside = np.all((G >= lo) & (G <= hi), axis=-1)
    assert inside.sum() > 500
    np.testing.assert_allclose(bone.grid[inside], (G @ a + c)[inside], atol=1e-6)
    # nothing outside the bone
    assert np.all(bone.grid[np.all((G < org + np.array([3, 2, 4]) * sp), axis=-1)] == 0)


def test_prepare_bone_crops_to_the_grid_box() -> None:
    labels = np.zeros((20, 20, 120), np.uint8)
    labels[8:12, 8:12, :] = 1  # a 120 mm rod, longer than a 16 x 2 mm grid
    hu = np.where(labels > 0, 1000.0, -1000.0).astype(np.float32)
    bone = prepare_bone(hu, labels, 1.0, None, "femur", grid_size=16, grid_spacing=2.0)
    kept = np.argwhere(bone.label_map > 0)
    pos = bone.volume.origin + kept * bone.volume.spacing  # prepared-frame mm
    assert np.abs(pos).max() <= 16.0 + 1e-9  # half the box = 16 x 2 / 2 mm
    assert bone.volume.data[bone.label_map == 0].max() == 0.0
    with pytest.raises(ValueError, match="exceeds the model grid"):
        prepare_bone(hu, labels, 1.0, None, "femur", grid_size=16, grid_spacing=2.0, crop_to_grid=False)


def test_prepare_bone_bad_inputs(tmp_path) -> None:
    hu = np.zeros((10, 10, 10), np.float32)
    lab = np.zeros((10, 10, 10), np.uint8)
    lab[2:6, 2:6, 2:6] = 1
    with pytest.raises(ValueError, match=r"no voxel has label \[4\] \(patella\)"):
        prepare_bone(hu, lab, 1.0, None, "patella")
    with pytest.raises(ValueError, match="differs from the CT shape"):
        prepare_bone(hu, lab[:9], 1.0, None, "femur")
    with pytest.raises(ValueError, match="too small"):
        prepare_bone(hu[:1], lab[:1], 1.0, None, "femur")
    tiny = np.zeros_like(lab)
    tiny[3, 3, 3] = 1
    with pytest.raises(ValueError, match="only 1 voxels"):
        prepare_bone(hu, tiny, 1.0, None, "femur")
    bad = hu.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        prepare_bone(bad, lab, 1.0, None, "femur")
    with pytest.raises(ValueError, match="unknown name 'hip'"):
        prepare_bone(hu, lab, 1.0, None, "hip")
    with pytest.raises(ValueError, match="grid_spacing"):
        prepare_bone(hu, lab, 1.0, None, "femur", grid_spacing=0.0)
    # a user's own label values
    lab7 = lab * 7
    assert prepare_bone(hu, lab7, 1.0, None, "femur", label_values={"femur": 7}, grid_size=8).labels == (7,)
    # files whose affines differ are named in the error
    nib = pytest.importorskip("nibabel")
    aff = np.diag([1.0, 1.0, 1.0, 1.0])
    nib.save(nib.Nifti1Image(hu, aff), tmp_path / "ct.nii.gz")
    shifted = aff.copy()
    shifted[0, 3] = 5.0
    nib.save(nib.Nifti1Image(lab, shifted), tmp_path / "labels.nii.gz")
    with pytest.raises(ValueError, match="labels.nii.gz: affine differs"):
        prepare_bone_from_files(tmp_path / "ct.nii.gz", tmp_path / "labels.nii.gz", "femur")
    nib.save(nib.Nifti1Image(lab, aff), tmp_path / "labels.nii.gz")
    assert prepare_bone_from_files(tmp_path / "ct.nii.gz", tmp_path / "labels.nii.gz", "femur", grid_size=8).labels == (1,)


# ----------------------------------------------------------------------------- the stream


def small_cfg(**kw) -> DataConfig:
    base = dict(
        source="synthetic", patients=2, val_patients=0, phantom_spacing=1.5, n_points=512, pool_size=20_000,
        image_size=48, pixel_spacing=3.0, views_per_volume=2, num_workers=0,
    )
    base.update(kw)
    return DataConfig(**base)


@pytest.fixture(scope="module")
def patients(tmp_path_factory):
    cfg = small_cfg()
    return prepare_patients(cfg, ["3", "4"], "femur", 16, 3.0, workers=1, progress=False), cfg


def test_samples_follow_the_projection_geometry(patients) -> None:
    """Independent check of a sample: numpy projection with K and the pose gives the
    sample's uv and pixel; every in-image point is in exactly its pixel's positive
    set; the mask is where the clean bone DRR is positive."""
    dirs, cfg = patients
    s = DrrDataset(dirs, cfg, batch_size=2, seed=5, num_batches=1, augment=False).batch_samples(0)[1]
    pts = s["points"].double().numpy()
    cam = pts @ s["pose"][:3, :3].numpy().T + s["pose"][:3, 3].numpy()
    uvw = cam @ s["K"].numpy().T
    uv = uvw[:, :2] / uvw[:, 2:]
    np.testing.assert_allclose(s["uv"].numpy(), uv, atol=1e-3)
    w = h = cfg.image_size
    r = np.rint(uv).astype(int)
    inside = (r[:, 0] >= 0) & (r[:, 0] < w) & (r[:, 1] >= 0) & (r[:, 1] < h)
    pix = np.where(inside, r[:, 1] * w + r[:, 0], -1)
    np.testing.assert_array_equal(s["pixel"].numpy(), pix)
    ip, ind = s["indptr"].numpy(), s["indices"].numpy()
    assert ip.shape == (h * w + 1,) and ip[-1] == inside.sum()
    rows = np.repeat(np.arange(h * w), np.diff(ip))
    np.testing.assert_array_equal(np.sort(ind), np.flatnonzero(inside))  # each point once
    np.testing.assert_array_equal(pix[ind], rows)  # ... in its own pixel's row
    assert set(s) >= {"volume", "points", "drr", "mask", "indptr", "indices", "pixel", "pose", "K"}
    assert s["volume"].shape == (1, 16, 16, 16) and s["drr"].shape == (1, h, w) and s["mask"].shape == (1, h, w)
    np.testing.assert_array_equal(s["mask"].numpy() > 0, s["drr"].numpy() > cfg.mask_threshold)
    assert s["mask"].flatten()[s["pixel"][s["pixel"] >= 0]].float().mean() > 0.95  # points land on the bone


def test_stream_is_deterministic_and_independent_of_workers(patients) -> None:
    dirs, cfg = patients
    from kneereg.data import make_loader

    def batches(seed: int, workers: int, start: int = 0):
        ds = DrrDataset(dirs, cfg, batch_size=4, seed=seed, num_batches=3, start_batch=start)
        return list(make_loader(ds, workers))

    a, b = batches(1, 0), batches(1, 2)
    assert len(a) == len(b) == 3
    for x, y in zip(a, b):
        for k in x:
            assert torch.equal(x[k], y[k]), k
    c = batches(2, 0)
    assert not torch.equal(a[0]["drr"], c[0]["drr"])
    # resuming the stream at batch 2 gives batch 2
    for k, v in batches(1, 0, start=2)[0].items():
        assert torch.equal(v, a[2][k]), k


def test_collate_offsets_the_csr(patients) -> None:
    dirs, cfg = patients
    samples = DrrDataset(dirs, cfg, batch_size=4, seed=3, num_batches=1).batch_samples(0)
    b = collate(samples)
    hw, n = cfg.image_size**2, cfg.n_points
    assert b["indptr"].shape == (4 * hw + 1,) and b["points"].shape == (4, n, 3)
    for i, s in enumerate(samples):
        rows = b["indptr"][i * hw : (i + 1) * hw + 1]
        np.testing.assert_array_equal((rows - rows[0]).numpy(), s["indptr"].numpy())
        got = b["indices"][rows[0] : rows[-1]] - i * n
        np.testing.assert_array_equal(got.numpy(), s["indices"].numpy())
    # views of one group share a patient and one volume entry
    assert b["volume_index"][0] == b["volume_index"][1] and b["volume"].shape[0] == len(set(b["patient"].tolist()))
    for i in range(4):
        assert torch.equal(b["volume"][b["volume_index"][i]], samples[i]["volume"])


def test_full_ct_rendering_adds_tissue_but_keeps_the_bone_mask(tmp_path) -> None:
    bone_cfg = small_cfg(cache_dir=str(tmp_path), render="bone")
    full_cfg = small_cfg(cache_dir=str(tmp_path), render="full")
    bone_dirs = prepare_patients(bone_cfg, ["3"], "femur", 16, 3.0, workers=1, progress=False)
    full_dirs = prepare_patients(full_cfg, ["3"], "femur", 16, 3.0, workers=1, progress=False)
    a = DrrDataset(bone_dirs, bone_cfg, 2, seed=9, augment=False).batch_samples(0)[0]
    b = DrrDataset(full_dirs, full_cfg, 2, seed=9, augment=False).batch_samples(0)[0]
    assert torch.equal(a["pose"], b["pose"]) and torch.equal(a["points"], b["points"])
    assert torch.equal(a["mask"], b["mask"])
    assert bool((b["drr"] >= a["drr"] - 1e-4).all()) and float((b["drr"] - a["drr"]).max()) > 0.5  # soft tissue


def test_bone_only_views_of_a_full_render_are_the_bone_render(tmp_path) -> None:
    """``p_bone_only``: a training view drawn bone-only is the bone's own line integral,
    the same image ``render="bone"`` gives (the same labelled traversal, other tissue
    left out); a share between 0 and 1 mixes both kinds; validation streams never."""
    bone_cfg = small_cfg(cache_dir=str(tmp_path), render="bone", views_per_volume=4)
    bone_dirs = prepare_patients(bone_cfg, ["3"], "femur", 16, 3.0, workers=1, progress=False)
    a = DrrDataset(bone_dirs, bone_cfg, 4, seed=9, augment=False).batch_samples(0)
    kinds = {}
    for p in (1.0, 0.5):
        # (the training stream with the image augmentation itself switched off)
        cfg = small_cfg(cache_dir=str(tmp_path), render="full", views_per_volume=4, p_bone_only=p, augment={"enabled": False})
        dirs = prepare_patients(cfg, ["3"], "femur", 16, 3.0, workers=1, progress=False)
        b = DrrDataset(dirs, cfg, 4, seed=9, augment=True).batch_samples(0)
        kinds[p] = []
        for x, y in zip(a, b):
            assert torch.equal(x["pose"], y["pose"]) and torch.equal(x["mask"], y["mask"])
            scale = float(x["drr"].abs().max())
            same = float((x["drr"] - y["drr"]).abs().max()) <= 1e-4 * scale
            assert same or float((y["drr"] - x["drr"]).max()) > 0.5  # bone-only, or with its tissue
            kinds[p].append(same)
    assert all(kinds[1.0])
    assert 0 < sum(kinds[0.5]) < 4  # a draw per view (seeded: these four views mix both)
    val = DrrDataset(dirs, cfg, 4, seed=9, augment=False).batch_samples(0)
    assert all(float((y["drr"] - x["drr"]).max()) > 0.5 for x, y in zip(a, val))  # whole knee
    with pytest.raises(ValueError, match="p_bone_only"):
        small_cfg(render="full", p_bone_only=1.5)
    with pytest.raises(ValueError, match="render='full'"):
        small_cfg(render="bone", p_bone_only=0.5)


def test_dataset_bad_inputs(patients) -> None:
    dirs, cfg = patients
    with pytest.raises(ValueError, match="multiple of views_per_volume"):
        DrrDataset(dirs, cfg, batch_size=3)
    with pytest.raises(ValueError, match="at least one patient"):
        DrrDataset([], cfg, batch_size=2)
    with pytest.raises(ValueError, match="render"):
        small_cfg(render="surface")
    with pytest.raises(ValueError, match="n_points"):
        small_cfg(n_points=0)
    with pytest.raises(ValueError, match="source"):
        build_patient(PatientSpec("atlas", "0", "femur", 16, 3.0))


# ----------------------------------------------------------------------------- augmentation


def test_augment_is_seeded_configurable_and_off_at_eval() -> None:
    img = np.zeros((40, 40), np.float32)
    img[10:30, 15:25] = 2.0
    cfg = AugmentConfig(p_background=1, p_poisson=1, p_blur=1, p_gamma=1, p_noise=1, p_offset=1)
    a = augment_image(img, np.random.default_rng(0), cfg)
    b = augment_image(img, np.random.default_rng(0), cfg)
    c = augment_image(img, np.random.default_rng(1), cfg)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and np.isfinite(a).all() and a.dtype == np.float32
    assert np.corrcoef(a.ravel(), img.ravel())[0, 1] > 0.3  # the bone is still there
    np.testing.assert_array_equal(augment_image(img, np.random.default_rng(0), AugmentConfig(enabled=False)), img)
    none = AugmentConfig(p_background=0, p_poisson=0, p_blur=0, p_gamma=0, p_noise=0, p_offset=0)
    np.testing.assert_array_equal(augment_image(img, np.random.default_rng(0), none), img)
    # background only: adds a non-negative smooth field
    bg = augment_image(img, np.random.default_rng(0), AugmentConfig(p_background=1, p_poisson=0, p_blur=0, p_gamma=0, p_noise=0, p_offset=0))
    assert (bg - img).min() >= 0 and (bg - img).max() > 0.5
    with pytest.raises(ValueError, match="p_blur"):
        AugmentConfig(p_blur=1.5)
    with pytest.raises(ValueError, match="gamma"):
        AugmentConfig(gamma=(2.0, 1.0))
    with pytest.raises(ValueError, match="NaN"):
        augment_image(np.full((4, 4), np.nan, np.float32), np.random.default_rng(0), cfg)


def test_real_ct_with_user_labels_diffdrr_chest() -> None:
    """DiffDRR's bundled chest CT and its TotalSegmentator mask (anisotropic voxels,
    user label values): one vertebra (TotalSegmentator value 35) is cropped,
    re-centred and resampled, and renders as a DRR."""
    diffdrr = pytest.importorskip("diffdrr")
    from pathlib import Path

    from kneereg import Pose, Projector, render_drr

    root = Path(diffdrr.__file__).parent / "data"
    if not (root / "cxr.nii.gz").exists():
        pytest.skip("diffdrr without its bundled chest CT")
    bone = prepare_bone_from_files(root / "cxr.nii.gz", root / "mask.nii.gz", "vertebra", label_values={"vertebra": 35}, grid_size=32, grid_spacing=3.0)
    assert bone.labels == (35,) and bone.grid.shape == (32, 32, 32)
    np.testing.assert_allclose(bone.volume.spacing, [0.703125, 0.703125, 2.5], rtol=1e-6)
    assert int((bone.label_map > 0).sum()) == 22_164  # all of the label's voxels (inside the 96 mm box)
    # the prepared frame is centred on the vertebra
    idx = np.argwhere(bone.label_map > 0)
    np.testing.assert_allclose((bone.volume.origin + idx * bone.volume.spacing).mean(0), 0.0, atol=1e-6)
    assert bone.grid.max() > 0.02 and bone.grid[0].max() == 0  # bone inside, empty border
    img = render_drr(bone.volume, Pose.canonical_view(0.0), Projector(shape=(64, 64)))
    assert img.max() > 0.5 and (img > 0).mean() < 0.5


def test_reposed_groups_flex_the_other_bones_as_the_studies_radiographs(tmp_path) -> None:
    """``p_articulate``: a training group's whole-CT DRRs with the other bones flexed
    ``d`` deg away from the CT's posture equal an independent composition -- the CT with
    those bones' voxels set to water at the view's pose, plus their contrast over water
    moved by :func:`kneereg.anatomy.flexion_moves` -- while the model's bone, its mask
    and labels stay; validation streams are never re-posed; bad settings are named."""
    from pathlib import Path

    from kneereg import Volume, render_drr
    from kneereg.anatomy import femur_frame_of, flexion_moves
    from kneereg.data.patients import load_patient_cache
    from kneereg.io.ct import MU_WATER

    deg = 40.0
    cfgs = {p: small_cfg(cache_dir=str(tmp_path), render="full", views_per_volume=2, p_articulate=p, articulate_deg=(deg, deg), augment={"enabled": False})
            for p in (0.0, 1.0)}
    dirs = prepare_patients(cfgs[1.0], ["3"], "femur", 16, 3.0, workers=1, progress=False)
    still = DrrDataset(dirs, cfgs[0.0], 2, seed=4, augment=True).batch_samples(0)
    moved = DrrDataset(dirs, cfgs[1.0], 2, seed=4, augment=True).batch_samples(0)
    b = load_patient_cache(Path(dirs[0])).bone
    lab, full = np.asarray(b.full_label_map), b.full
    frame = femur_frame_of(lab, full.spacing, full.origin)
    assert frame is not None
    pat = lab == 4  # the synthetic knee's patella
    assert pat.any()
    mu = np.asarray(full.data)
    tissue = Volume(np.where(pat, np.float32(MU_WATER), mu).astype(np.float32), full.spacing, full.origin)
    contrast = Volume(np.where(pat, np.maximum(mu - MU_WATER, 0), 0).astype(np.float32), full.spacing, full.origin)
    move = flexion_moves(frame, deg)["patella"]
    proj = cfgs[1.0].projector()
    for s, m in zip(still, moved):
        for k in ("pose", "mask", "uv", "points", "indices"):
            assert torch.equal(s[k], m[k]), k
        T = s["pose"].numpy()
        want = render_drr(tissue, T, proj) + render_drr(contrast, T @ move, proj)
        got = m["drr"][0].numpy()
        np.testing.assert_allclose(got, want, atol=2e-4 * want.max())
        assert np.abs(got - s["drr"][0].numpy()).max() > 0.05 * want.max()  # the patella moved
    val = DrrDataset(dirs, cfgs[1.0], 2, seed=4, augment=False).batch_samples(0)
    assert all(torch.equal(v["drr"], s["drr"]) for v, s in zip(val, still))
    for bad in ({"p_articulate": 1.5}, {"articulate_deg": (50.0, 10.0)}, {"articulate_deg": (0.0, float("nan"))}, {"articulate_deg": 30.0}):
        with pytest.raises(ValueError, match="p_articulate|articulate_deg"):
            small_cfg(render="full", **bad)
    with pytest.raises(ValueError, match="render='full'"):
        small_cfg(render="bone", p_articulate=0.5)
