"""Procedural knee cohort: determinism, anatomy, HU, frames, landmarks, file I/O.

Properties are measured independently from the generated arrays (label counts,
distance transforms, PCA of the label map), never compared with numbers the
generator itself reports.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage

from kneereg.phantom import FEMORAL_LANDMARKS, KneeParams, load_patient, make_knee, write_cohort
from kneereg.phantom.cli import add_synth_parser

SP = 2.0  # mm: coarse grid keeps the suite fast


def _coords(knee, mask):
    """(N, 3) bone-frame coordinates (mm) of the voxels in mask."""
    return knee.origin + np.argwhere(mask) * np.asarray(knee.spacing)


@pytest.fixture(scope="module")
def right_knee():
    p = dataclasses.replace(KneeParams.sample(11), side="right")
    return make_knee(p, spacing=SP)


def test_sample_is_seeded():
    assert KneeParams.sample(5) == KneeParams.sample(5)
    assert KneeParams.sample(5) != KneeParams.sample(6)
    sides = {KneeParams.sample(s).side for s in range(20)}
    assert sides == {"left", "right"}
    p = KneeParams.sample(7)
    assert KneeParams.from_dict(json.loads(json.dumps(p.to_dict()))) == p


def test_make_knee_is_deterministic():
    a, b = make_knee(3, spacing=4.0), make_knee(3, spacing=4.0)
    np.testing.assert_array_equal(a.hu, b.hu)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert a.landmarks.keys() == b.landmarks.keys()
    for k in a.landmarks:
        np.testing.assert_array_equal(a.landmarks[k], b.landmarks[k])
    c = make_knee(4, spacing=4.0)
    assert a.hu.shape != c.hu.shape or not np.array_equal(a.hu, c.hu)


def test_volume_layout(right_knee):
    k = right_knee
    assert k.hu.dtype == np.float32 and k.labels.dtype == np.uint8
    assert k.hu.shape == k.labels.shape and k.hu.ndim == 3
    # Centred on 0 (DESIGN.md): origin = -(shape - 1) / 2 * spacing.
    np.testing.assert_allclose(k.origin, -(np.asarray(k.hu.shape) - 1) / 2 * np.asarray(k.spacing))
    extent = np.asarray(k.hu.shape) * SP
    assert 100 <= extent[0] <= 220 and 100 <= extent[1] <= 300 and 220 <= extent[2] <= 300
    # Femur above (+axis 2), tibia below.
    zf = _coords(k, k.labels == 1)[:, 2].mean()
    zt = _coords(k, k.labels == 2)[:, 2].mean()
    assert zf > zt + 60
    # Joint line (lowest femur point) near the middle of the volume.
    assert abs(_coords(k, k.labels == 1)[:, 2].min()) < 40


def test_labels_and_bone_volumes(right_knee):
    k = right_knee
    assert set(np.unique(k.labels)) == {0, 1, 2, 3, 4}
    cm3 = {lab: (k.labels == lab).sum() * SP**3 / 1000 for lab in range(1, 5)}
    assert 100 < cm3[1] < 450, cm3  # distal femur, 120-160 mm of it
    assert 70 < cm3[2] < 350, cm3  # proximal tibia
    assert 4 < cm3[3] < 60, cm3  # fibula head and shaft
    assert 6 < cm3[4] < 40, cm3  # patella (adult ~ 15-20 cm^3)
    # Bones do not touch (joint spaces): no femur voxel is face-adjacent to tibia/patella.
    grown = ndimage.binary_dilation(k.labels == 1)
    assert not np.any(grown & (k.labels == 2)) and not np.any(grown & (k.labels == 4))
    # Patella anterior to the femur, fibula lateral (+x for a right knee) and posterior.
    cf, ct = _coords(k, k.labels == 1).mean(0), _coords(k, k.labels == 2).mean(0)
    assert _coords(k, k.labels == 4).mean(0)[1] > cf[1] + 20
    fib = _coords(k, k.labels == 3).mean(0)
    assert fib[0] > ct[0] + 15 and fib[1] < ct[1]


def test_hu_ranges_per_tissue(right_knee):
    k = right_knee
    hu, lab = k.hu, k.labels
    assert hu.min() >= -1024 and np.all(hu[0, 0, :] == -1000)  # air in the corners
    femur = lab == 1
    depth = ndimage.distance_transform_edt(femur, sampling=k.spacing)  # mm below the surface
    z = k.origin[2] + np.arange(hu.shape[2]) * SP
    shaft = femur & (z >= z.max() - 30)[None, None, :]
    # Cortex: the shaft's outer shell is compact bone.
    shell = shaft & (depth > 0.5 * SP) & (depth <= 0.5 * SP + 2.0)
    assert np.median(hu[shell]) > 1000, np.median(hu[shell])
    assert np.percentile(hu[femur], 99.9) < 2000
    # Marrow: deep inside the shaft (the medullary canal).
    canal = shaft & (depth > k.params.cortical_thickness_shaft + 4.0)
    assert canal.sum() > 10 and -100 < np.median(hu[canal]) < 100, np.median(hu[canal])
    # Trabecular bone: deep inside the condyles.
    zj = _coords(k, femur)[:, 2].min()
    condyles = femur & (z <= zj + 35)[None, None, :] & (depth > 7.0)
    med = np.median(hu[condyles])
    assert condyles.sum() > 20 and 100 < med < 500, med
    assert hu[condyles].std() > 40  # textured, not flat
    # Soft tissue: inside the limb but outside the bones.
    body = (hu > -900) & (lab == 0) & (ndimage.distance_transform_edt(lab == 0) > 2)
    soft = hu[body]
    assert -130 < np.median(soft) < 80
    assert np.mean((soft > -140) & (soft < -60)) > 0.05  # fat
    assert np.mean((soft > 20) & (soft < 90)) > 0.2  # muscle


def test_no_soft_tissue_is_air_outside_bones():
    k = make_knee(KneeParams.sample(2), spacing=3.0, soft_tissue=False)
    far = ndimage.distance_transform_edt(k.labels == 0, sampling=k.spacing) > 4.0
    # Air, except partial volume of bone too thin to cover a voxel centre (tubercles).
    assert np.mean(k.hu[far] < -900) > 0.999 and np.median(k.hu[far]) == -1000
    full = make_knee(KneeParams.sample(2), spacing=3.0)
    np.testing.assert_array_equal(full.labels, k.labels)  # same grid, same bones


def test_left_is_mirror_of_right():
    p = dataclasses.replace(KneeParams.sample(21), side="right")
    r = make_knee(p, spacing=3.0)
    left = make_knee(p.mirrored(), spacing=3.0)
    assert left.hu.shape == r.hu.shape
    agree = np.mean(left.labels[::-1] == r.labels)
    assert agree > 0.999, agree
    for name, v in r.landmarks.items():
        np.testing.assert_allclose(left.landmarks[name], v * np.array([-1.0, 1.0, 1.0]), atol=1e-6)
    # Fibula on the lateral side: +x for the right knee, -x for the left.
    assert _coords(r, r.labels == 3)[:, 0].mean() > 0 > _coords(left, left.labels == 3)[:, 0].mean()


def test_femoral_landmarks_on_femur_surface(right_knee):
    k = right_knee
    femur = k.labels == 1
    outside_dist = ndimage.distance_transform_edt(~femur, sampling=k.spacing)
    inside_dist = ndimage.distance_transform_edt(femur, sampling=k.spacing)
    for name in FEMORAL_LANDMARKS:
        p = k.landmarks[name]
        assert p.shape == (3,)
        i, j, l = k.voxel_of(p)
        nb = k.labels[i - 1 : i + 2, j - 1 : j + 2, l - 1 : l + 2]
        assert (nb == 1).any() and (nb != 1).any(), f"{name} not on the femur surface"
        # Within a voxel of the label boundary either side.
        assert min(outside_dist[i, j, l], inside_dist[i, j, l]) <= 1.5 * SP, name


def test_landmark_sides_and_extremes(right_knee):
    k = right_knee
    lm = k.landmarks
    # Right knee: lateral is +axis 0.
    for part in ("epicondyle", "posterior_condyle", "distal_condyle"):
        assert lm[f"medial_{part}"][0] < lm[f"lateral_{part}"][0] - 20, part
    f = _coords(k, k.labels == 1)
    zj = f[:, 2].min()
    slab = f[(f[:, 2] > zj) & (f[:, 2] < zj + 45)]
    # Epicondyles are the medial/lateral extremes of the condylar block.
    assert abs(lm["medial_epicondyle"][0] - slab[:, 0].min()) <= 1.5 * SP
    assert abs(lm["lateral_epicondyle"][0] - slab[:, 0].max()) <= 1.5 * SP
    # Posterior condyles are the posterior extremes; distal condyles the lowest points.
    assert abs(min(lm["medial_posterior_condyle"][1], lm["lateral_posterior_condyle"][1]) - f[:, 1].min()) <= 1.5 * SP
    assert abs(min(lm["medial_distal_condyle"][2], lm["lateral_distal_condyle"][2]) - zj) <= 1.5 * SP
    assert lm["medial_posterior_condyle"][1] < lm["medial_distal_condyle"][1] - 10
    # Tibial plateau landmarks sit on the tibia, below the femur.
    for name in ("medial_tibial_plateau", "lateral_tibial_plateau"):
        i, j, l = k.voxel_of(lm[name])
        assert (k.labels[i - 1 : i + 2, j - 1 : j + 2, l - 1 : l + 2] == 2).any(), name
        assert lm[name][2] < lm[name.replace("tibial_plateau", "distal_condyle")][2]
    i, j, l = k.voxel_of(lm["patella_center"])
    assert k.labels[i, j, l] == 4


def _long_axis(pts: np.ndarray) -> np.ndarray:
    """Principal axis of a point cloud (PCA), pointing to +axis 2."""
    c = pts - pts.mean(0)
    w, v = np.linalg.eigh(c.T @ c)
    a = v[:, -1]
    return a if a[2] > 0 else -a


@pytest.mark.parametrize("flexion,varus", [(0.0, 0.0), (18.0, 0.0), (30.0, 0.0), (0.0, 6.0)])
def test_flexion_and_varus_measured_by_pca(flexion, varus):
    p = dataclasses.replace(
        KneeParams.sample(8),
        side="right",
        flexion=flexion,
        varus_valgus=varus,
        femur_shaft_bow=0.0,
        tibia_shaft_bow=0.0,
        femur_extent=160.0,
        tibia_extent=140.0,
        femur_flare_length=55.0,
    )
    k = make_knee(p, spacing=SP, soft_tissue=False)
    f, t = _coords(k, k.labels == 1), _coords(k, k.labels == 2)
    zj = f[:, 2].min()
    fa = _long_axis(f[f[:, 2] > zj + 100])  # straight femoral shaft
    ta = _long_axis(t[t[:, 2] < zj - 75])  # straight tibial shaft
    sag = np.degrees(np.arctan2(ta[1], ta[2]) - np.arctan2(fa[1], fa[2]))
    cor = np.degrees(np.arctan2(ta[0], ta[2]) - np.arctan2(fa[0], fa[2]))
    # Flexion: the distal tibia swings posterior, so its upward axis tilts anterior.
    assert abs(sag - flexion) < 3.0, (sag, flexion)
    # Varus (right knee): distal tibia toward medial (-x), the upward axis tilts +x.
    assert abs(cor - varus) < 3.0, (cor, varus)


def test_write_load_round_trip(tmp_path):
    meta = write_cohort(tmp_path / "c", 3, seed=4, spacing=4.0, progress=False)
    assert meta["split"]["held_out"] == ["patient_002"] and len(meta["split"]["train"]) == 2
    on_disk = json.loads((tmp_path / "c" / "cohort.json").read_text())
    assert on_disk["split"] == meta["split"] and len(on_disk["patients"]) == 3
    params = KneeParams.from_dict(on_disk["patients"][1]["params"])
    ref = make_knee(params, spacing=4.0)
    d = tmp_path / "c" / "patient_001"
    img = nib.load(str(d / "ct.nii.gz"))
    assert img.get_data_dtype() == np.int16 and nib.load(str(d / "labels.nii.gz")).get_data_dtype() == np.uint8
    np.testing.assert_allclose(img.affine[:3, :3], np.diag(ref.spacing))
    np.testing.assert_allclose(img.affine[:3, 3], ref.origin)
    got = load_patient(d)
    np.testing.assert_array_equal(got.labels, ref.labels)
    np.testing.assert_array_equal(got.hu, np.rint(ref.hu))
    np.testing.assert_allclose(got.origin, ref.origin)
    assert got.spacing == ref.spacing and got.params == params
    for name, v in ref.landmarks.items():
        np.testing.assert_allclose(got.landmarks[name], v)
        # NIfTI world frame = bone frame: the affine maps the landmark's voxel back to it.
        ijk = np.linalg.solve(img.affine, np.r_[v, 1.0])[:3]
        np.testing.assert_allclose(img.affine[:3, :3] @ ijk + img.affine[:3, 3], v)
    assert not list(d.glob(".*tmp*"))  # no temp files left behind


def test_load_errors_name_the_file(tmp_path):
    write_cohort(tmp_path, 1, seed=1, spacing=5.0, progress=False)
    d = tmp_path / "patient_000"
    (d / "labels.nii.gz").write_bytes(b"not a nifti file")
    with pytest.raises(ValueError, match="labels.nii.gz"):
        load_patient(d)
    (d / "ct.nii.gz").unlink()
    with pytest.raises(FileNotFoundError, match="ct.nii.gz"):
        load_patient(d)
    write_cohort(tmp_path, 1, seed=1, spacing=5.0, progress=False)
    lab = nib.load(str(d / "labels.nii.gz"))
    nib.save(nib.Nifti1Image(np.asarray(lab.dataobj)[:-1], lab.affine), str(d / "labels.nii.gz"))
    with pytest.raises(ValueError, match="shape"):
        load_patient(d)
    write_cohort(tmp_path, 1, seed=1, spacing=5.0, progress=False)
    (d / "landmarks.json").write_text("{broken")
    with pytest.raises(ValueError, match="landmarks.json"):
        load_patient(d)


@pytest.mark.parametrize(
    "kwargs,match",
    [({"n_patients": 0}, "n_patients"), ({"n_patients": -3}, "-3"), ({"spacing": 0.0}, "spacing"), ({"seed": "a"}, "seed")],
)
def test_write_cohort_bad_input(tmp_path, kwargs, match):
    args = {"n_patients": 1, "seed": 0, "spacing": 5.0, "progress": False, **kwargs}
    with pytest.raises(ValueError, match=match):
        write_cohort(tmp_path, **args)


def test_bad_params_and_spacing():
    with pytest.raises(ValueError, match="seed"):
        KneeParams.sample(1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="side"):
        KneeParams(side="up")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="flexion"):
        KneeParams(flexion=120.0)
    with pytest.raises(ValueError, match="spacing"):
        make_knee(0, spacing=-1.0)
    with pytest.raises(ValueError, match="params_or_seed"):
        make_knee("knee")  # type: ignore[arg-type]


def test_synth_cli(tmp_path):
    parser = argparse.ArgumentParser()
    add_synth_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["synth", "--patients", "1", "--out", str(tmp_path / "c"), "--spacing", "5", "--no-soft-tissue", "--quiet"])
    assert args.func(args) == 0
    k = load_patient(tmp_path / "c" / "patient_000")
    assert np.median(k.hu[k.labels == 0]) == -1000  # no soft tissue
