"""2-D-only fine-tuning: films read from pose JSONs, only the 2-D encoder moves, and
the accuracy metric is bounded and rises when training on the evaluation films."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kneereg.finetune import FinetuneConfig, film_accuracy, finetune, read_films
from kneereg.geometry import Pose, Projector
from kneereg.io.ct import hu_to_mu
from kneereg.models.model import CorrespondenceModel
from kneereg.phantom import make_knee
from kneereg.register import default_model_path


@pytest.fixture(scope="module")
def film_dir(tmp_path_factory):
    import nibabel as nib

    from kneereg.capture import realistic_radiograph
    from kneereg.io.images import write_image
    from kneereg.volume import Volume

    d = tmp_path_factory.mktemp("films")
    k = make_knee(8, spacing=2.0)
    aff = np.diag([*k.spacing, 1.0])
    aff[:3, 3] = k.origin
    nib.save(nib.Nifti1Image(np.round(k.hu).astype(np.int16), aff), str(d / "ct.nii.gz"))
    nib.save(nib.Nifti1Image(k.labels, aff), str(d / "labels.nii.gz"))
    proj = Projector()
    centre = np.argwhere(k.labels == 1).mean(0) * np.asarray(k.spacing) + k.origin
    shift = np.eye(4)
    shift[:3, 3] = -centre
    for i, az in enumerate((0.0, 80.0)):
        cam = Pose.canonical_view(az, 700.0).matrix @ shift
        img = realistic_radiograph(Volume(hu_to_mu(k.hu), k.spacing, k.origin), Pose.from_matrix(cam), proj, np.random.default_rng(i))
        write_image(d / f"film{i}.png", img, proj.pixel_spacing, bits=16)
        # relative paths, as a moved folder of kneereg register outputs would have
        (d / f"film{i}.json").write_text(json.dumps({"bone": "femur", "matrix": cam.tolist(), "radiographs": [f"film{i}.png"], "ct": "ct.nii.gz",
                                                      "labels": "labels.nii.gz", "projectors": [proj.to_dict()]}))
    (d / "unverified.json").write_text(json.dumps({"bone": "femur", "unverified_matrix": np.eye(4).tolist()}))
    return d


def test_films_are_read_and_only_the_2d_encoder_moves(film_dir) -> None:
    films = read_films(film_dir, "femur")
    assert len(films) == 2 and films[0].image.shape == (128, 128)
    model = CorrespondenceModel.load(default_model_path("femur"))
    before3d = [p.detach().clone() for p in model.encoder3d.parameters()]
    before2d = [p.detach().clone() for p in model.encoder2d.parameters()]
    acc0 = film_accuracy(model, films, "femur")
    finetune(model, films, FinetuneConfig(steps=50, batch_size=2))  # the default lr; a converged encoder needs more than 25 steps to gain on 2 films
    assert all(torch.equal(a, b) for a, b in zip(before3d, model.encoder3d.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(before2d, model.encoder2d.parameters()))
    assert all(p.requires_grad for p in model.encoder3d.parameters())  # restored for later training
    acc1 = film_accuracy(model, films, "femur")
    assert 0.0 <= acc0 <= 1.0 and acc1 > acc0  # trained on these very films: it must fit them better


def test_bad_film_folders_are_clear_errors(tmp_path, film_dir) -> None:
    with pytest.raises(FileNotFoundError):
        read_films(tmp_path / "nope", "femur")
    (tmp_path / "a.json").write_text(json.dumps({"matrix": np.eye(4).tolist(), "ct": "x.nii.gz"}))
    with pytest.raises(ValueError, match="missing"):
        read_films(tmp_path, "femur")
    with pytest.raises(ValueError, match="no film JSON"):
        read_films(film_dir, "patella")


def test_the_loss_settings_default_to_the_models_recipe() -> None:
    """FinetuneConfig's None settings are the model's training recipe
    (``meta["train_config"]``), given ones win, and a model without a recipe gets the
    early training defaults."""
    from kneereg.finetune import RECIPE_FALLBACK, _resolved, recipe_settings

    model = CorrespondenceModel.load(default_model_path("femur"))
    tc = model.meta["train_config"]
    cfg = _resolved(FinetuneConfig(), model)
    assert (cfg.n_points, cfg.pixels_per_image, cfg.tau, cfg.fg_weight) == (tc["data"]["n_points"], tc["loss"]["pixels_per_image"], tc["loss"]["tau"], tc["loss"]["fg_weight"])
    assert _resolved(FinetuneConfig(n_points=1000, tau=0.1), model).n_points == 1000
    assert recipe_settings(object()) == RECIPE_FALLBACK
