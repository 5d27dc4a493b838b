"""The correspondence losses against a naive per-pixel reference and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from kneereg.losses import (
    correspondence_loss,
    foreground_bce,
    multi_positive_infonce,
    oracle_feature_loss,
    positive_mask,
    sample_pixels,
    select_pixels,
    summed_feature_infonce,
)


def make_batch(seed: int, b: int = 2, n: int = 40, h: int = 5, w: int = 6, d: int = 4):
    """Random features and a random point->pixel assignment, as a batch CSR built
    independently of the code under test (numpy argsort)."""
    rng = np.random.default_rng(seed)
    g = torch.from_numpy(rng.normal(size=(b, d, h, w)))  # (B, d, H, W) float64
    f = torch.from_numpy(rng.normal(size=(b, n, d)))  # (B, N, d)
    pixel = rng.integers(-1, h * w // 2, size=(b, n))  # half the image stays empty, some outside
    rows = [(bi * h * w + p, bi * n + i) for bi in range(b) for i, p in enumerate(pixel[bi]) if p >= 0]
    rows.sort()
    counts = np.bincount([r for r, _ in rows], minlength=b * h * w)
    indptr = torch.from_numpy(np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
    indices = torch.tensor([c for _, c in rows], dtype=torch.int64)
    return g, f, pixel, indptr, indices


def naive_loss(g, f, pixel, pixels, valid, tau, variant="logsumexp"):
    """Per-pixel Python loop over the selected pixels, in float64 with math.log/exp."""
    b, d, h, w = g.shape
    total, count = 0.0, 0
    for bi in range(b):
        sel = [int(p) for p, ok in zip(pixels[bi], valid[bi]) if ok]
        for p in sel:
            gu = g[bi, :, p // w, p % w].numpy()
            pos = [i for i in range(f.shape[1]) if pixel[bi, i] == p]
            if not pos:
                continue
            if variant == "logsumexp":
                num = sum(math.exp(gu @ f[bi, i].numpy() / tau) for i in pos)
                den = sum(math.exp(gu @ f[bi, j].numpy() / tau) for j in range(f.shape[1]))
            else:
                agg = {q: sum(f[bi, i].numpy() for i in range(f.shape[1]) if pixel[bi, i] == q) for q in sel}
                num = math.exp(gu @ agg[p] / tau)
                den = sum(math.exp(gu @ agg[q] / tau) for q in sel)
            total += -math.log(num / den)
            count += 1
    return total / count


@pytest.mark.parametrize("variant", ["logsumexp", "summed"])
@pytest.mark.parametrize("per_image", [7, 1000])
def test_loss_matches_naive_loop(variant: str, per_image: int) -> None:
    g, f, pixel, indptr, indices = make_batch(seed=per_image)
    b, _, h, w = g.shape
    gen = torch.Generator().manual_seed(0)
    sel = select_pixels(indptr, indices, b, h * w, f.shape[1], per_image, gen)
    got = correspondence_loss(g, f, sel, tau=0.5, variant=variant)
    want = naive_loss(g, f, pixel, sel.pixels, sel.valid, 0.5, variant)
    assert got.item() == pytest.approx(want, rel=1e-10)


def test_sample_pixels_only_nonempty_and_all_when_enough() -> None:
    _, f, pixel, indptr, _ = make_batch(seed=3)
    b, hw = pixel.shape[0], 30
    pixels, valid = sample_pixels(indptr, b, hw, per_image=hw)
    for bi in range(b):
        nonempty = set(int(p) for p in pixel[bi] if p >= 0)
        chosen = set(int(p) for p, ok in zip(pixels[bi], valid[bi]) if ok)
        assert chosen == nonempty  # every non-empty pixel once, no empty one
    small, small_valid = sample_pixels(indptr, b, hw, per_image=3)
    assert small.shape == (b, 3) and bool(small_valid.all())


def test_positive_mask_equals_pixel_membership() -> None:
    _, f, pixel, indptr, indices = make_batch(seed=5)
    b, n = pixel.shape
    pixels, valid = sample_pixels(indptr, b, 30, per_image=30)
    mask = positive_mask(pixels, valid, indptr, indices, 30, n)  # (B, P, N)
    want = (torch.from_numpy(pixel)[:, None, :] == pixels[:, :, None]) & valid[..., None]
    assert torch.equal(mask, want)


@pytest.mark.parametrize("fn", [multi_positive_infonce, summed_feature_infonce])
def test_gradcheck_float64(fn) -> None:
    g, f, pixel, indptr, indices = make_batch(seed=11, b=2, n=12, h=3, w=3, d=3)
    sel = select_pixels(indptr, indices, 2, 9, 12, per_image=4, generator=torch.Generator().manual_seed(1))
    from kneereg.losses import gather_pixel_features

    gp = gather_pixel_features(g, sel.pixels).detach().requires_grad_(True)  # (B, P, d)
    fp = f.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a, c: fn(a, c, sel.positives, sel.valid, 0.7), (gp, fp), eps=1e-6, atol=1e-6
    )


def test_loss_minimal_when_pixels_equal_their_positives() -> None:
    """Orthonormal codes: pixel u's positives all carry code c_u. With g_u = c_u the
    loss has the closed form log(k e^{1/tau} + (N - k)) - log(k e^{1/tau}) for k
    positives per pixel, and any perturbation of g on the unit sphere raises it."""
    d, npix, k, tau = 8, 8, 3, 0.2
    codes = torch.eye(d, dtype=torch.float64)  # (d, d) orthonormal
    f = codes.repeat_interleave(k, dim=0)[None]  # (1, N=npix*k, d), point i -> pixel i // k
    n = f.shape[1]
    positives = (torch.arange(n)[None, :] // k == torch.arange(npix)[:, None])[None]  # (1, P, N)
    valid = torch.ones(1, npix, dtype=torch.bool)
    g = codes[None].clone()  # (1, P, d)
    best = multi_positive_infonce(g, f, positives, valid, tau)
    closed = math.log(k * math.exp(1 / tau) + (n - k)) - math.log(k * math.exp(1 / tau))
    assert best.item() == pytest.approx(closed, rel=1e-12)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        noisy = torch.nn.functional.normalize(g + 0.3 * torch.randn(g.shape, generator=gen, dtype=torch.float64), dim=-1)
        assert multi_positive_infonce(noisy, f, positives, valid, tau) > best
    # a wrong assignment (pixel u looks like u+1's positives) is much worse
    assert multi_positive_infonce(g.roll(1, dims=1), f, positives, valid, tau) > best + 1.0


def test_bad_inputs() -> None:
    g, f, pixel, indptr, indices = make_batch(seed=2)
    with pytest.raises(ValueError, match="indptr"):
        sample_pixels(indptr[:-1], 2, 30, 4)
    with pytest.raises(ValueError, match="per_image"):
        sample_pixels(indptr, 2, 30, 0)
    sel = select_pixels(indptr, indices, 2, 30, f.shape[1], 4)
    with pytest.raises(ValueError, match="tau"):
        correspondence_loss(g, f, sel, tau=0.0)
    with pytest.raises(ValueError, match="variant"):
        correspondence_loss(g, f, sel, tau=0.1, variant="mean")
    with pytest.raises(ValueError, match="point_feats"):
        correspondence_loss(g, f[:, :, :2], sel, tau=0.1)
    with pytest.raises(ValueError, match="own sample"):
        positive_mask(sel.pixels, sel.valid, indptr, indices, 30, 5)
    empty = torch.zeros(2 * 30 + 1, dtype=torch.int64)
    sel0 = select_pixels(empty, torch.zeros(0, dtype=torch.int64), 2, 30, f.shape[1], 4)
    with pytest.raises(ValueError, match="non-empty positive set"):
        correspondence_loss(g, f, sel0, tau=0.1)


def test_foreground_bce_closed_form() -> None:
    logit = torch.tensor([[[[0.0, 2.0]]]])
    mask = torch.tensor([[[[1.0, 0.0]]]])
    want = (math.log(2.0) + math.log(1 + math.exp(2.0))) / 2
    assert foreground_bce(logit, mask).item() == pytest.approx(want, rel=1e-6)
    with pytest.raises(ValueError, match="shapes differ"):
        foreground_bce(logit, mask[..., :1])


def test_oracle_feature_loss_closed_form() -> None:
    """Pixel 0's positives are points 0 and 1 (mean direction (1, 1)/sqrt2), pixel 1's
    point 2 only; a pixel without positives is ignored, and no gradient reaches the points."""
    f = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.0, 2.0]]], requires_grad=True)  # (1, 3, 2)
    g = torch.tensor([[[1.0, 0.0], [math.cos(0.3), math.sin(0.3)], [5.0, 5.0]]], requires_grad=True)
    pos = torch.tensor([[[True, True, False], [False, False, True], [False, False, False]]])
    valid = torch.tensor([[True, True, True]])
    loss = oracle_feature_loss(g, f, pos, valid)
    expected = ((1 - math.cos(math.pi / 4)) + (1 - math.cos(math.pi / 2 - 0.3))) / 2
    assert loss.item() == pytest.approx(expected, abs=1e-6)
    loss.backward()
    assert f.grad is None or float(f.grad.abs().sum()) == 0.0
    assert float(g.grad[0, 2].abs().sum()) == 0.0  # no positives: no gradient
    with pytest.raises(ValueError, match="positive"):
        oracle_feature_loss(g, f, torch.zeros_like(pos), valid)


def test_chunked_logsumexp_matches_the_dense_one(monkeypatch) -> None:
    """The loss's all-points logsumexp, chunked forward and backward (chunks of 4 over
    N = 11: a ragged last chunk), equals ``bmm(...).logsumexp(-1)`` and its gradient."""
    from kneereg.losses import _BmmLogSumExp

    monkeypatch.setattr(_BmmLogSumExp, "CHUNK", 4)
    gen = torch.Generator().manual_seed(5)
    g = torch.randn(2, 3, 5, dtype=torch.float64, generator=gen, requires_grad=True)
    f = torch.randn(2, 11, 5, dtype=torch.float64, generator=gen, requires_grad=True)
    w = torch.randn(2, 3, dtype=torch.float64, generator=gen)
    (got_g, got_f) = torch.autograd.grad((_BmmLogSumExp.apply(g, f) * w).sum(), (g, f))
    (want_g, want_f) = torch.autograd.grad((torch.bmm(g, f.transpose(1, 2)).logsumexp(-1) * w).sum(), (g, f))
    assert torch.allclose(_BmmLogSumExp.apply(g, f), torch.bmm(g, f.transpose(1, 2)).logsumexp(-1), rtol=0, atol=1e-12)
    assert torch.allclose(got_g, want_g, rtol=0, atol=1e-12) and torch.allclose(got_f, want_f, rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(lambda a, c: _BmmLogSumExp.apply(a, c), (g, f))


def test_sparse_positive_logsumexp_matches_the_masked_dense_one() -> None:
    """The positives' logsumexp from their logits alone equals the dense masked one;
    rows without a positive or not valid are ignored, as the dense form ignores them."""
    gen = torch.Generator().manual_seed(6)
    g = torch.randn(2, 4, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    f = torch.randn(2, 9, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    positives = torch.rand(2, 4, 9, generator=gen) < 0.3
    positives[0, 1] = False  # no positive: unused
    positives[1, 2, 0] = True
    valid = torch.ones(2, 4, dtype=torch.bool)
    valid[1, 2] = False
    tau = 0.3
    logits = torch.bmm(g, f.transpose(1, 2)) / tau
    use = valid & positives.any(-1)
    keep = positives | ~use[..., None]
    dense = (logits.logsumexp(-1) - logits.masked_fill(~keep, float("-inf")).logsumexp(-1))[use].mean()
    got = multi_positive_infonce(g, f, positives, valid, tau)
    assert got.item() == pytest.approx(dense.item(), rel=1e-12)
    for a, b in zip(torch.autograd.grad(got, (g, f)), torch.autograd.grad(dense, (g, f))):
        assert torch.allclose(a, b, rtol=0, atol=1e-12)


def test_chunked_logsumexp_without_point_gradients() -> None:
    """Points that need no gradient (a frozen 3-D encoder's) get none; the pixels'
    gradient is the same as when both are differentiated."""
    from kneereg.losses import _BmmLogSumExp

    gen = torch.Generator().manual_seed(8)
    g = torch.randn(2, 3, 4, dtype=torch.float64, generator=gen, requires_grad=True)
    f = torch.randn(2, 700, 4, dtype=torch.float64, generator=gen)
    (only,) = torch.autograd.grad(_BmmLogSumExp.apply(g, f).sum(), (g,))
    fg = f.clone().requires_grad_(True)
    both, of_f = torch.autograd.grad(_BmmLogSumExp.apply(g, fg).sum(), (g, fg))
    assert torch.allclose(only, both, rtol=0, atol=1e-12) and of_f.shape == f.shape
