"""Landmarks from the 3-D embedding: the LOPO decoder on vectors of known identity, the
atlas file, and locating a knee's own landmarks from an atlas of that knee."""

from __future__ import annotations

import numpy as np
import pytest

from kneereg.landmarks import LandmarkAtlas, build_atlas, decode_lopo, landmark_features, landmark_offsets, locate
from kneereg.models.model import CorrespondenceModel
from kneereg.phantom import FEMORAL_LANDMARKS, make_knee
from kneereg.register import default_model_path, embedding_id


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_lopo_decoder_recovers_separable_identities_and_counts_confusions() -> None:
    rng = np.random.default_rng(0)
    names = list(FEMORAL_LANDMARKS)
    dirs = _unit(rng.normal(size=(len(names), 16)))
    pats = [{n: _unit(dirs[i] + 0.1 * rng.normal(size=16)) for i, n in enumerate(names)} for _ in range(8)]
    order, conf = decode_lopo(pats)
    assert order == names and np.array_equal(conf, np.diag([8] * len(names)))
    # patient 0's two epicondyles swapped: exactly those two vectors are decoded as each other
    pats[0]["medial_epicondyle"], pats[0]["lateral_epicondyle"] = pats[0]["lateral_epicondyle"], pats[0]["medial_epicondyle"]
    _, conf = decode_lopo(pats)
    assert conf[0, 1] == 1 and conf[1, 0] == 1 and np.trace(conf) == 8 * len(names) - 2
    _, part = decode_lopo(pats, score=[0])
    assert part.sum() == len(names) and part[0, 1] == 1


def test_atlas_round_trip(tmp_path) -> None:
    class M:  # only the bone name is read
        class config:
            bone = "femur"

    rng = np.random.default_rng(1)
    pats = [{"medial_epicondyle": _unit(rng.normal(size=8)), "lateral_epicondyle": _unit(rng.normal(size=8))} for _ in range(5)]
    offs = [{n: rng.normal(size=3) for n in p} for p in pats]
    atlas = build_atlas(M, "abc", pats, offs)
    atlas.save(tmp_path / "a.json")
    back = LandmarkAtlas.load(tmp_path / "a.json")
    assert back.names == atlas.names and np.allclose(back.centroids, atlas.centroids, atol=1e-6) and back.patients == 5
    assert np.allclose(back.offsets[0], np.mean([o["medial_epicondyle"] for o in offs], 0), atol=1e-3)
    own = np.stack([p["medial_epicondyle"] for p in pats]) @ back.centroids[0]
    assert np.allclose(sorted(own), back.self_similarity[0], atol=1e-4)


def test_locate_finds_a_knees_own_landmarks_from_its_own_atlas() -> None:
    model = CorrespondenceModel.load(default_model_path("femur")).eval()
    k = make_knee(6, spacing=2.0, soft_tissue=False)
    lm = {n: np.asarray(k.landmarks[n]) for n in FEMORAL_LANDMARKS}
    feats = landmark_features(model, k.hu, k.labels, k.spacing, k.origin, lm)
    assert set(feats) == set(FEMORAL_LANDMARKS)
    offs = landmark_offsets(k.labels, k.spacing, k.origin, lm, "femur")
    atlas = build_atlas(model, embedding_id(model), [feats], [offs])
    got = locate(model, atlas, k.hu, k.labels, k.spacing, k.origin, weight=20.0)  # the embedding weighed in
    err = [np.linalg.norm(np.asarray(got[n]["xyz"]) - lm[n]) for n in FEMORAL_LANDMARKS]
    # the prior is exact here and the landmark's own feature matches best near it: a few mm (2 mm voxels)
    assert np.median(err) < 4.0, err
    prior = [np.linalg.norm(np.asarray(got[n]["prior_xyz"]) - lm[n]) for n in FEMORAL_LANDMARKS]
    assert max(prior) < 1e-6
    only_prior = locate(model, atlas, k.hu, k.labels, k.spacing, k.origin, weight=0.0)
    assert all(only_prior[n]["xyz"] == only_prior[n]["prior_xyz"] for n in FEMORAL_LANDMARKS)
    assert all(0.0 <= got[n]["confidence"] <= 1.0 for n in FEMORAL_LANDMARKS)
    with pytest.raises(ValueError, match="atlas of the femur"):
        locate(CorrespondenceModel.load(default_model_path("patella")), atlas, k.hu, k.labels, k.spacing, k.origin)
