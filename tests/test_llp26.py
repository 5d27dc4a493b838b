"""LLP26 real-anatomy knees: mesh decoding, labels, frames, landmarks, split, I/O.

Skipped when the optional package ``musculoskeletal-models`` (MPL-2.0) is absent.
Properties are measured on the generated arrays (label counts, centroids,
distance transforms) or against files of the package the generator does not use
(the atlas mean ``.geof`` meshes), not against numbers the generator reports.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

pytest.importorskip("musculoskeletal.models")

from kneereg.phantom import FEMORAL_LANDMARKS, load_patient  # noqa: E402
from kneereg.phantom import llp26 as L  # noqa: E402
from kneereg.phantom.cli import add_synth_parser  # noqa: E402
from kneereg.phantom.cohort import write_cohort  # noqa: E402

SP = 2.0
SUBJECT = L.LLP26_TRAIN[1]


@pytest.fixture(scope="module")
def knee() -> L.LLP26Knee:
    return L.make_llp26_knee(SUBJECT, spacing=SP, seed=3)


def _coords(k: L.LLP26Knee, mask: np.ndarray) -> np.ndarray:
    return k.origin + np.argwhere(mask) * np.asarray(k.spacing)


def test_split_is_by_subject_and_disjoint() -> None:
    train, held = set(L.LLP26_TRAIN), set(L.LLP26_HELD_OUT)
    assert not train & held
    assert train | held == set(L.llp26_subjects()) == set(range(26))
    assert len(held) == 6
    assert all(L.subject_split(s) == "held_out" for s in held)
    assert all(L.subject_split(s) == "train" for s in train)
    with pytest.raises(ValueError, match="26"):
        L.make_llp26_knee(26)


def test_pca_layout_matches_atlas_mean_meshes() -> None:
    """The mean of the 26 rebuilt subjects equals the package's mean .geof meshes
    (files the decoder never reads), bone by bone."""
    root = L._package_root()
    for bone, geof in (
        ("femur", "femur_left_mean_rigid_LLP26.geof"),
        ("patella", "patella_left_mean_rigid_LLP26.geof"),
        ("tibiafibula", "tibia_fibula_cubic_left_mean_rigid_LLP26.geof"),
    ):
        fp = json.loads((root / "atlas_meshes" / geof).read_text())["field_parameters"]
        ref = np.array([[float(fp[k][f"dim {d}"]) for d in range(3)] for k in sorted(fp)])
        mean = np.mean([L.subject_nodes(s, bone) for s in range(26)], axis=0)
        np.testing.assert_allclose(mean, ref, atol=1e-6)
        # Subjects differ from each other (the weights are per subject, not zeros).
        assert np.abs(L.subject_nodes(0, bone) - L.subject_nodes(1, bone)).max() > 1.0


@pytest.mark.parametrize("subject", [0, 13, 25])
def test_meshes_are_closed_outward_and_plausible(subject: int) -> None:
    m = L._model()
    ml = {"femur": (300, 800), "patella": (8, 40), "tibia": (180, 550), "fibula": (20, 120)}
    for bone, mesh, elems in (
        ("femur", "femur", None),
        ("patella", "patella", None),
        ("tibia", "tibiafibula", L._TIBIA_ELEMENTS),
        ("fibula", "tibiafibula", L._FIBULA_ELEMENTS),
    ):
        v, f = L.triangulate(m.meshes[mesh], L.subject_nodes(subject, mesh), 6, elems)
        assert L.closed_manifold(f), bone
        vol_ml = L.mesh_volume(v, f) / 1000.0
        assert ml[bone][0] < vol_ml < ml[bone][1], (bone, vol_ml)


def test_every_label_present_with_plausible_volume(knee: L.LLP26Knee) -> None:
    assert knee.hu.dtype == np.float32 and knee.labels.dtype == np.uint8
    assert knee.hu.shape == knee.labels.shape
    assert set(np.unique(knee.labels)) == {0, 1, 2, 3, 4}
    vox_ml = float(np.prod(knee.spacing)) / 1000.0
    vol = {lab: (knee.labels == lab).sum() * vox_ml for lab in (1, 2, 3, 4)}
    assert 60 < vol[1] < 450, vol  # cropped femur: condyles + 120-160 mm of shaft
    assert 50 < vol[2] < 350, vol  # cropped tibia
    assert 3 < vol[3] < 60, vol  # cropped fibula
    # The patella lies wholly inside the volume: its label volume is its mesh volume.
    pat_mesh = L.llp26_surfaces(SUBJECT, knee.params, SP)[0]["patella"].volume() / 1000.0
    assert abs(vol[4] - pat_mesh) < 0.15 * pat_mesh, (vol[4], pat_mesh)


def test_frame_femur_above_tibia_fibula_lateral_centred(knee: L.LLP26Knee) -> None:
    c = {lab: _coords(knee, knee.labels == lab).mean(axis=0) for lab in (1, 2, 3, 4)}
    assert c[1][2] > c[2][2] + 60.0  # femur above tibia along +axis 2
    assert c[4][1] > c[1][1] + 15.0  # patella anterior (+axis 1) of the femur
    assert c[3][0] < c[2][0] - 10.0  # left knee: the fibula (lateral) toward -axis 0
    assert c[3][1] < c[2][1]  # ... and posterior
    # Femoral shaft along axis 2: top slab of femur voxels centred on the distal femur's x.
    fem = _coords(knee, knee.labels == 1)
    top = fem[fem[:, 2] > fem[:, 2].max() - 20.0]
    assert np.ptp(top[:, 0]) < 45.0 and np.ptp(top[:, 1]) < 45.0
    # Origin centres the volume; the joint line is near the middle of axis 2.
    extent = (np.asarray(knee.hu.shape) - 1) * np.asarray(knee.spacing)
    np.testing.assert_allclose(knee.origin, -extent / 2.0)
    joint = 0.5 * (knee.landmarks["medial_distal_condyle"][2] + knee.landmarks["medial_tibial_plateau"][2])
    assert abs(joint) < 30.0


def test_tibiofemoral_and_patellofemoral_contact(knee: L.LLP26Knee) -> None:
    """Bones articulated: a joint space (no overlap, no wide gap) between femur and
    tibia, and between patella and femur (distance transforms of the label map)."""
    sp = knee.spacing
    d_fem = ndimage.distance_transform_edt(knee.labels != 1, sampling=sp)
    for lab, lo, hi in ((2, 1.5, 10.0), (4, 1.5, 8.0)):
        gap = d_fem[knee.labels == lab].min()
        assert lo <= gap <= hi, (lab, gap)


def test_hu_ranges_cortex_marrow_soft_tissue(knee: L.LLP26Knee) -> None:
    hu, lab = knee.hu, knee.labels
    femur = lab == 1
    depth = ndimage.distance_transform_edt(femur, sampling=knee.spacing)
    shell = femur & (depth <= 2.0)
    assert np.percentile(hu[shell], 90) > 900.0  # cortical shell
    z = knee.origin[2] + np.arange(hu.shape[2]) * knee.spacing[2]
    shaft = femur & (z[None, None, :] > z.max() - 40.0)
    canal = shaft & (depth >= 8.0)
    assert canal.any() and np.median(hu[canal]) < 150.0  # fatty marrow in the shaft
    condyle = femur & (z[None, None, :] < knee.landmarks["medial_epicondyle"][2]) & (depth >= 6.0)
    assert 120.0 < np.median(hu[condyle]) < 700.0  # trabecular epiphysis
    soft = (lab == 0) & (hu > -300.0)
    assert soft.sum() > 0.2 * lab.size  # a limb around the bones
    assert np.median(hu[soft]) < 120.0
    assert hu.min() >= -1024.0 and hu.max() <= 3071.0
    assert (hu[0, 0, :] < -900.0).all()  # air in the volume's corner


def test_landmarks_on_femur_surface_and_anatomical(knee: L.LLP26Knee) -> None:
    femur = knee.labels == 1
    d_in = ndimage.distance_transform_edt(femur, sampling=knee.spacing)
    d_out = ndimage.distance_transform_edt(~femur, sampling=knee.spacing)
    for name in FEMORAL_LANDMARKS:
        i, j, k = knee.voxel_of(knee.landmarks[name])
        d = d_in[i, j, k] if femur[i, j, k] else d_out[i, j, k]
        assert d <= 1.5 * SP, (name, d)
    lm = knee.landmarks
    assert lm["medial_epicondyle"][0] > lm["lateral_epicondyle"][0] + 60.0  # left knee: medial +axis 0
    for side in ("medial", "lateral"):
        assert lm[f"{side}_posterior_condyle"][1] < lm[f"{side}_epicondyle"][1] - 10.0
        assert lm[f"{side}_distal_condyle"][2] < lm[f"{side}_epicondyle"][2] - 10.0
        assert lm[f"{side}_tibial_plateau"][2] < lm[f"{side}_distal_condyle"][2]


def test_deterministic_and_right_side_is_mirror(knee: L.LLP26Knee) -> None:
    right = L.make_llp26_knee(SUBJECT, spacing=SP, seed=3, side="right")
    assert right.params.side == "right" and knee.params.side == "left"
    np.testing.assert_array_equal(right.hu, knee.hu[::-1])
    np.testing.assert_array_equal(right.labels, knee.labels[::-1])
    for name, v in knee.landmarks.items():
        np.testing.assert_array_equal(right.landmarks[name], v * np.array([-1.0, 1.0, 1.0]))


def test_cohort_and_cli_write_llp26(tmp_path: Path) -> None:
    import argparse

    parser = argparse.ArgumentParser()
    add_synth_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "c"
    args = parser.parse_args(
        ["synth", "--source", "llp26", "--patients", "1", "--out", str(out), "--spacing", "5", "--no-soft-tissue", "--quiet"]
    )
    assert args.func(args) == 0
    meta = json.loads((out / "cohort.json").read_text())
    assert meta["source"] == "llp26" and meta["llp26"]["license"] == "MPL-2.0"
    assert meta["llp26"]["subject_split"]["held_out"] == list(L.LLP26_HELD_OUT)
    assert meta["patients"][0]["subject"] == 0 and meta["split"] == {"train": ["patient_000"], "held_out": []}
    k = load_patient(out / "patient_000")
    assert set(np.unique(k.labels)) == {0, 1, 2, 3, 4}
    # The split follows the subjects: patient i is subject i % 26.
    with pytest.raises(ValueError, match="source"):
        write_cohort(tmp_path / "x", 1, source="ct")


def test_cohort_split_never_mixes_subjects(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, knee: L.LLP26Knee) -> None:
    """27 patients (subject 0 twice): every patient of a held-out subject is held out."""
    built: list[int] = []

    def fake(subject: int, spacing: float = 1.0, soft_tissue: bool = True, seed: int = 0) -> L.LLP26Knee:
        built.append(subject)
        small = L.LLP26Knee(
            hu=knee.hu[:4, :4, :4].copy(), labels=knee.labels[:4, :4, :4].copy(), spacing=knee.spacing,
            origin=knee.origin, landmarks={}, params=knee.params, subject=subject, info={"subject": subject},
        )
        return small

    monkeypatch.setattr(L, "make_llp26_knee", fake)
    meta = write_cohort(tmp_path / "c", 27, source="llp26", progress=False)
    assert built == [i % 26 for i in range(27)]
    by_name = {p["name"]: p["subject"] for p in meta["patients"]}
    assert {by_name[n] for n in meta["split"]["held_out"]} == set(L.LLP26_HELD_OUT)
    assert not {by_name[n] for n in meta["split"]["train"]} & set(L.LLP26_HELD_OUT)
    assert len(meta["split"]["train"]) + len(meta["split"]["held_out"]) == 27
