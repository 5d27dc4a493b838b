"""Training shapes beyond the LLP26 subjects: the training-only shape model, warps,
scaling and the shape checks. Skipped without ``musculoskeletal-models``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("musculoskeletal.models")

from kneereg.phantom import llp26 as L  # noqa: E402
from kneereg.phantom import llp26_ssm as S  # noqa: E402
from kneereg.phantom.cohort import write_cohort  # noqa: E402


def test_shape_model_uses_training_subjects_only() -> None:
    m = S.train_shape_model()
    assert set(m.subjects) == set(L.LLP26_TRAIN) and not set(m.subjects) & set(L.LLP26_HELD_OUT)
    with pytest.raises(ValueError, match="held out"):
        S.TrainShapeModel((0, 1, L.LLP26_HELD_OUT[0]))
    for bone in S.MESHES:
        assert m.n_modes(bone) == len(L.LLP26_TRAIN) - 1  # S subjects span S - 1 modes about their mean
        # a training subject is reproduced exactly by its own weights ...
        x = L.subject_nodes(L.LLP26_TRAIN[3], bone)
        assert np.abs(m.nodes(bone, m.project(bone, x)) - x).max() < 1e-6
        # ... a held-out one is not (its shape is not in the model: no leak)
        y = L.subject_nodes(L.LLP26_HELD_OUT[0], bone)
        assert np.abs(m.nodes(bone, m.project(bone, y)) - y).max() > 0.5


def test_mode_weights_are_truncated_and_standard() -> None:
    m = S.train_shape_model()
    rng = np.random.default_rng(0)
    w = np.stack([m.project("patella", m.sample(rng, max_sd=1.5)["patella"]) for _ in range(300)])
    assert np.abs(w).max() <= 1.5 + 1e-6
    # N(0, 1) truncated at +-1.5 has SD 0.7686 (closed form); 300 x 19 draws pin it to ~2%
    assert abs(w.std() - 0.7686) < 0.03


def test_bspline_warp_is_smooth_bounded_and_one_to_one() -> None:
    rng = np.random.default_rng(1)
    pts = {"a": rng.uniform(0.0, 120.0, size=(2000, 3))}
    assert np.array_equal(S.bspline_warp(pts, rng, 0.0)["a"], pts["a"])
    out = S.bspline_warp(pts, np.random.default_rng(2), 2.5, 50.0)["a"]
    disp = np.linalg.norm(out - pts["a"], axis=1)
    assert 0.5 < disp.mean() < 8.0 and disp.max() < 0.4 * 50.0 * np.sqrt(3)
    # Jacobian determinant by central differences (the lattice spans the points it
    # is given, so all the offset copies are warped as one set): positive everywhere
    h = 1e-3
    base = rng.uniform(10.0, 110.0, size=(300, 3))
    offsets = [e * h for e in np.eye(3)] + [-e * h for e in np.eye(3)]
    both = S.bspline_warp({"x": np.concatenate([base + d for d in offsets])}, np.random.default_rng(2), 2.5, 50.0)["x"]
    n = len(base)
    jac = np.stack([(both[a * n : (a + 1) * n] - both[(3 + a) * n : (4 + a) * n]) / (2 * h) for a in range(3)], axis=2)
    assert np.linalg.det(jac).min() > 0.5


def test_scale_shape_about_each_centroid() -> None:
    pts = {"a": np.array([[0.0, 0, 0], [2, 0, 0]]), "b": np.array([[10.0, 10, 10], [10, 14, 10]])}
    out = S.scale_shape(pts, np.array([2.0, 0.5, 1.0]))
    np.testing.assert_allclose(out["a"], [[-1, 0, 0], [3, 0, 0]])
    np.testing.assert_allclose(out["b"], [[10, 11, 10], [10, 13, 10]])


def test_check_shape_accepts_subjects_and_rejects_folded_or_shrunk_bones() -> None:
    s = L.LLP26_TRAIN[0]
    nodes = {b: L.subject_nodes(s, b) for b in S.MESHES}
    assert S.check_shape(L.ShapeNodes("t-own", nodes, s)).ok
    # fold the femur: reflect the nodes above the mid-shaft plane through it -> the
    # surface passes through itself
    fem = nodes["femur"].copy()
    c = fem.mean(axis=0)
    axis = np.linalg.svd(fem - c)[2][0]
    h = (fem - c) @ axis
    fem[h > 20.0] -= 2.5 * (h[h > 20.0] - 20.0)[:, None] * axis
    v = S.check_shape(L.ShapeNodes("t-fold", {**nodes, "femur": fem}, s))
    assert not v.ok and "femur" in v.reason
    small = {**nodes, "patella": (nodes["patella"] - nodes["patella"].mean(0)) * 0.5 + nodes["patella"].mean(0)}
    v = S.check_shape(L.ShapeNodes("t-small", small, s))
    assert not v.ok and "patella: volume" in v.reason


def test_sampled_knee_and_cohort(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="held out"):
        S.sample_training_shape(0, f"subject:{L.LLP26_HELD_OUT[0]}")
    shape, info = S.sample_training_shape(5)
    assert info["kind"] == "ssm" and shape.subject == -1
    knee = L.make_llp26_knee(shape, spacing=3.0, soft_tissue=False, seed=5)
    assert knee.info["split"] == "train" and knee.info["shape"] == shape.key
    assert set(np.unique(knee.labels)) == {0, 1, 2, 3, 4}
    meta = write_cohort(tmp_path / "c", 2, seed=3, spacing=4.0, soft_tissue=False, progress=False, source="llp26-train")
    assert meta["split"]["held_out"] == []
    subj = [p["subject"] for p in meta["patients"]]
    assert subj == [L.LLP26_TRAIN[0], L.LLP26_TRAIN[1]]
    saved = json.loads((tmp_path / "c" / "cohort.json").read_text())
    assert saved["patients"][0]["llp26"]["shape_draw"]["kind"] == f"subject:{L.LLP26_TRAIN[0]}"
    mode = (tmp_path / "c" / "patient_000" / "ct.nii.gz").stat().st_mode & 0o777
    assert mode & 0o044  # readable by others under a usual umask, not mkstemp's 0600
