"""Encoders, trilinear point sampling and model persistence."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kneereg.models import (
    CorrespondenceModel,
    Encoder2D,
    Encoder3D,
    ModelConfig,
    UNet,
    sample_point_features,
)


def tiny_config(**kw) -> ModelConfig:
    base = dict(feature_dim=6, width3d=4, depth3d=2, width2d=4, depth2d=2, grid_size=16, grid_spacing=3.0)
    base.update(kw)
    return ModelConfig(**base)


def test_grid_sample_of_linear_volume_returns_the_linear_function() -> None:
    """A feature volume holding A x + c at every voxel centre x = origin + idx * spacing
    (anisotropic spacing, non-cubic shape, off-centre origin) must sample back A p + c
    at arbitrary bone-frame points inside the grid (trilinear is exact for linear)."""
    rng = np.random.default_rng(0)
    shape, spacing, origin = (5, 7, 9), np.array([1.5, 2.0, 0.7]), np.array([-3.0, 4.0, 10.0])
    a, c = rng.normal(size=(3, 3)), rng.normal(size=3)  # 3 channels
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1)  # (I, J, K, 3)
    centres = origin + idx * spacing  # (I, J, K, 3) bone mm
    feat = np.moveaxis(centres @ a.T + c, -1, 0)[None]  # (1, 3, I, J, K)
    hi = origin + (np.array(shape) - 1) * spacing
    pts = rng.uniform(origin, hi, size=(1, 200, 3))  # (1, N, 3)
    got = sample_point_features(torch.from_numpy(feat), torch.from_numpy(pts), origin, spacing)
    np.testing.assert_allclose(got[0].numpy(), pts[0] @ a.T + c, atol=1e-9)
    # exactly at a voxel centre: that voxel's value
    p = origin + np.array([2, 5, 1]) * spacing
    got = sample_point_features(torch.from_numpy(feat), torch.from_numpy(p[None, None]), origin, spacing)
    np.testing.assert_allclose(got[0, 0].numpy(), feat[0, :, 2, 5, 1], atol=1e-12)


def test_model_point_features_follow_the_centred_grid() -> None:
    cfg = tiny_config(normalize=False)
    g = cfg.grid_size
    axis = cfg.grid_origin + np.arange(g) * cfg.grid_spacing
    assert axis.mean() == pytest.approx(0.0)  # the grid is centred on the bone frame origin
    vol = torch.from_numpy(np.broadcast_to(axis[:, None, None], (g, g, g)).copy())[None, None].float()
    model = CorrespondenceModel(cfg)
    pts = torch.tensor([[[7.3, -2.0, 4.0], [-10.0, 3.0, 0.0]]])
    got = model.point_features(vol, pts)  # axis-0 coordinate sampled back
    np.testing.assert_allclose(got[0, :, 0].numpy(), [7.3, -10.0], atol=1e-5)


def test_unet_shapes_and_errors() -> None:
    net = UNet(3, 1, width=4, depth=2)
    assert net(torch.zeros(1, 1, 8, 12, 16)).shape == (1, 4, 8, 12, 16)
    with pytest.raises(ValueError, match="divisible by 4"):
        net(torch.zeros(1, 1, 8, 10, 16))
    with pytest.raises(ValueError, match="norm"):
        UNet(2, 1, norm="layer")
    with pytest.raises(ValueError, match="dims"):
        UNet(1, 1)


def test_encoder2d_ignores_intensity_scale_and_offset() -> None:
    torch.manual_seed(0)
    enc = Encoder2D(feature_dim=5, width=4, depth=2).eval()
    x = torch.rand(2, 1, 16, 16)
    f1, l1 = enc(x)
    f2, l2 = enc(4095.0 * x + 100.0)  # a 12-bit detector with an offset
    assert f1.shape == (2, 5, 16, 16) and l1.shape == (2, 1, 16, 16)
    torch.testing.assert_close(f1, f2, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(l1, l2, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="image"):
        enc(torch.rand(2, 16, 16))


def test_encoder3d_shape_and_errors() -> None:
    enc = Encoder3D(feature_dim=3, width=2, depth=2)
    assert enc(torch.zeros(2, 1, 8, 8, 8)).shape == (2, 3, 8, 8, 8)
    with pytest.raises(ValueError, match="volume"):
        enc(torch.zeros(2, 8, 8, 8))
    with pytest.raises(ValueError, match="input_scale"):
        Encoder3D(input_scale=0.0)


def test_shared_volume_pass_equals_separate_passes() -> None:
    torch.manual_seed(0)
    model = CorrespondenceModel(tiny_config()).eval()
    vols = torch.rand(2, 1, 16, 16, 16) * 0.05
    pts = torch.randn(3, 11, 3) * 10
    imgs = torch.rand(3, 1, 16, 16)
    index = torch.tensor([1, 0, 1])
    g, logit, f = model(vols, pts, index, imgs)
    for b in range(3):
        gb, lb, fb = model(vols[index[b] : index[b] + 1], pts[b : b + 1], torch.tensor([0]), imgs[b : b + 1])
        torch.testing.assert_close(f[b], fb[0])
        torch.testing.assert_close(g[b], gb[0])
    assert torch.allclose(f.norm(dim=-1), torch.ones(3, 11))  # normalize=True
    with pytest.raises(ValueError, match="volume_index"):
        model(vols, pts, torch.tensor([0, 2, 1]), imgs)
    with pytest.raises(ValueError, match="for this model"):
        model(torch.rand(1, 1, 8, 8, 8), pts, torch.zeros(3, dtype=torch.long), imgs)


def test_save_load_roundtrip(tmp_path) -> None:
    torch.manual_seed(1)
    model = CorrespondenceModel(tiny_config(bone="patella")).eval()
    path = tmp_path / "m.pt"
    model.save(path, note="x")
    loaded = CorrespondenceModel.load(path).eval()
    assert loaded.config == model.config and loaded.meta == {"note": "x"}
    vols, pts, imgs = torch.rand(1, 1, 16, 16, 16), torch.randn(1, 5, 3), torch.rand(1, 1, 16, 16)
    for a, b in zip(model(vols, pts, torch.tensor([0]), imgs), loaded(vols, pts, torch.tensor([0]), imgs)):
        torch.testing.assert_close(a, b)
    assert not (tmp_path / "m.pt.tmp").exists()
    with pytest.raises(FileNotFoundError):
        CorrespondenceModel.load(tmp_path / "missing.pt")
    torch.save({"weights": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a kneereg model"):
        CorrespondenceModel.load(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="grid_size"):
        ModelConfig(grid_size=20, depth3d=3)
