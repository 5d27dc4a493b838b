"""Training losses: the transmission-aware multi-positive InfoNCE (paper eq. 1), the
summed-feature ablation, an oracle-feature cosine term, and a foreground BCE for the
confidence head.

Positive sets arrive as one CSR over a batch (see :func:`kneereg.data.collate`):
row ``b * H * W + p`` lists the points projecting to pixel ``p`` of sample ``b``;
column ``b * N + i`` is point ``i`` of sample ``b``. Every sample's negatives (the
key bank of eq. 1) are its own ``N`` points. Nothing loops over pixels in Python:
sampled pixels are gathered, their positive sets are expanded with
``repeat_interleave`` into a ``(B, P, N)`` boolean mask and the two log-sum-exps
are masked reductions of one ``(B, P, N)`` logit tensor.

Example::

    >>> g = torch.randn(1, 4, 2, 2)                        # (B, d, H, W)
    >>> f = torch.randn(1, 3, 4)                           # (B, N, d)
    >>> indptr = torch.tensor([0, 1, 3, 3, 3])             # pixels 0 and 1 have points
    >>> indices = torch.tensor([2, 0, 1])
    >>> pix = sample_pixels(indptr, 1, 4, per_image=4)
    >>> loss = correspondence_loss(g, f, indptr, indices, pix, tau=0.1)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch.nn import functional as F

VARIANTS = ("logsumexp", "summed")


@dataclass
class PixelSelection:
    """Pixels picked for the loss in each image of a batch.

    ``pixels``: ``(B, P)`` int64 flat pixel index ``v * W + u``;
    ``valid``: ``(B, P)`` bool, False for padding (an image with fewer than P
    non-empty pixels); ``positives``: ``(B, P, N)`` bool, point i is on pixel p's ray.
    """

    pixels: Tensor
    valid: Tensor
    positives: Tensor


def _check_csr(indptr: Tensor, indices: Tensor, batch: int, num_pixels: int) -> None:
    if indptr.ndim != 1 or indptr.numel() != batch * num_pixels + 1:
        raise ValueError(
            f"indptr must have B*H*W+1 = {batch * num_pixels + 1} entries; got shape {tuple(indptr.shape)}"
        )
    if indices.ndim != 1 or int(indptr[-1]) != indices.numel():
        raise ValueError(
            f"indptr[-1] ({int(indptr[-1])}) must equal len(indices) ({indices.numel()})"
        )


def sample_pixels(
    indptr: Tensor,
    batch: int,
    num_pixels: int,
    per_image: int,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Pick up to ``per_image`` pixels with a non-empty positive set per image,
    uniformly without replacement.

    Args:
        indptr: ``(B * H * W + 1,)`` int64 batch CSR row pointer.
        batch: B. num_pixels: H * W. per_image: P.

    Returns:
        ``pixels (B, P')`` int64 and ``valid (B, P')`` bool with ``P' = min(P, H*W)``.
    """
    if per_image < 1:
        raise ValueError(f"per_image must be >= 1, got {per_image!r}")
    if indptr.ndim != 1 or indptr.numel() != batch * num_pixels + 1:
        raise ValueError(
            f"indptr must have B*H*W+1 = {batch * num_pixels + 1} entries; got shape {tuple(indptr.shape)}"
        )
    counts = (indptr[1:] - indptr[:-1]).view(batch, num_pixels)  # (B, HW)
    keys = torch.rand(batch, num_pixels, generator=generator, device="cpu").to(indptr.device)  # (B, HW)
    keys = keys.masked_fill(counts == 0, -1.0)
    top, pixels = keys.topk(min(per_image, num_pixels), dim=1)  # (B, P)
    return pixels, top >= 0


def positive_mask(
    pixels: Tensor,
    valid: Tensor,
    indptr: Tensor,
    indices: Tensor,
    num_pixels: int,
    num_points: int,
) -> Tensor:
    """Expand the CSR positive sets of selected pixels into a ``(B, P, N)`` bool mask.

    Args:
        pixels: ``(B, P)`` flat pixel indices; valid: ``(B, P)`` bool.
        indptr: ``(B * H * W + 1,)`` and indices ``(nnz,)``: batch CSR with global
            columns ``b * N + i``.
        num_pixels: H * W. num_points: N.
    """
    b, p = pixels.shape
    _check_csr(indptr, indices, b, num_pixels)
    device = pixels.device
    rows = pixels + torch.arange(b, device=device)[:, None] * num_pixels  # (B, P) CSR rows
    start = indptr[rows]  # (B, P)
    count = (indptr[rows + 1] - start) * valid  # (B, P), 0 for padding
    count, start = count.flatten(), start.flatten()  # (B*P,)
    total = int(count.sum())
    owner = torch.repeat_interleave(torch.arange(b * p, device=device), count)  # (total,)
    first = torch.cumsum(count, 0) - count  # (B*P,) offset of each row's run
    offset = torch.arange(total, device=device) - first[owner]  # (total,) position within the run
    cols = indices[start[owner] + offset] - (owner // p) * num_points  # (total,) local point index
    if total and (int(cols.min()) < 0 or int(cols.max()) >= num_points):
        raise ValueError(
            f"CSR indices must point into their own sample's N={num_points} points (b*N + i); "
            f"got local index range [{int(cols.min())}, {int(cols.max())}]"
        )
    mask = torch.zeros(b * p, num_points, dtype=torch.bool, device=device)  # (B*P, N)
    mask[owner, cols] = True
    return mask.view(b, p, num_points)


def select_pixels(
    indptr: Tensor,
    indices: Tensor,
    batch: int,
    num_pixels: int,
    num_points: int,
    per_image: int,
    generator: torch.Generator | None = None,
) -> PixelSelection:
    """:func:`sample_pixels` followed by :func:`positive_mask`."""
    pixels, valid = sample_pixels(indptr, batch, num_pixels, per_image, generator)
    return PixelSelection(pixels, valid, positive_mask(pixels, valid, indptr, indices, num_pixels, num_points))


def gather_pixel_features(pixel_map: Tensor, pixels: Tensor) -> Tensor:
    """``(B, d, H, W)`` map and ``(B, P)`` flat pixels -> ``(B, P, d)`` features."""
    b, d = pixel_map.shape[:2]
    flat = pixel_map.flatten(2)  # (B, d, HW)
    return flat.gather(2, pixels[:, None, :].expand(b, d, -1)).transpose(1, 2)  # (B, P, d)


def multi_positive_infonce(
    pixel_feats: Tensor,
    point_feats: Tensor,
    positives: Tensor,
    valid: Tensor,
    tau: float,
) -> Tensor:
    """Eq. (1), averaged over the valid pixels.

    ``loss_u = logsumexp_j <g_u, f_j>/tau - logsumexp_{i in P(u)} <g_u, f_i>/tau``.

    Args:
        pixel_feats: ``(B, P, d)``; point_feats: ``(B, N, d)``.
        positives: ``(B, P, N)`` bool; valid: ``(B, P)`` bool (rows without any
            positive are ignored).
        tau: temperature (> 0).
    """
    _check_feats(pixel_feats, point_feats, positives, valid, tau)
    use = _used(valid, positives)  # (B, P)
    g = pixel_feats / tau
    every = _BmmLogSumExp.apply(g, point_feats)  # (B, P)
    return (every - _positive_logsumexp(g, point_feats, positives, use))[use].mean()


class _BmmLogSumExp(torch.autograd.Function):
    """``(B, P, d), (B, N, d) -> (B, P)``: ``logsumexp_j <g_u, f_j>`` over all N points,
    in chunks of :attr:`CHUNK` points, forward and backward (which recomputes each
    chunk's softmax): the (B, P, N) logits -- 67 MB at 16 x 32 x 32768 -- are never held
    and the chunks stay in cache, which on a CPU makes the step's loss several times
    cheaper than ``bmm(...).logsumexp(-1)`` (the same values to float rounding; timings:
    ``benchmarks/train.py --loss both``)."""

    CHUNK = 512

    @staticmethod
    def forward(ctx: Any, g: Tensor, f: Tensor) -> Tensor:
        b, p, _ = g.shape
        top = torch.full((b, p), float("-inf"), dtype=g.dtype, device=g.device)
        acc = torch.zeros(b, p, dtype=g.dtype, device=g.device)
        for a in range(0, f.shape[1], _BmmLogSumExp.CHUNK):
            logits = torch.bmm(g, f[:, a : a + _BmmLogSumExp.CHUNK].transpose(1, 2))
            new = torch.maximum(top, logits.amax(-1))
            acc = acc * (top - new).exp() + (logits - new[..., None]).exp().sum(-1)
            top = new
        lse = top + acc.log()
        ctx.save_for_backward(g, f, lse)
        return lse

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:
        g, f, lse = ctx.saved_tensors
        need_g, need_f = ctx.needs_input_grad
        gg = torch.zeros_like(g) if need_g else None
        gf = torch.empty_like(f) if need_f else None  # no gradient for a frozen 3-D encoder's points
        for a in range(0, f.shape[1], _BmmLogSumExp.CHUNK):
            fc = f[:, a : a + _BmmLogSumExp.CHUNK]
            w = (torch.bmm(g, fc.transpose(1, 2)) - lse[..., None]).exp_().mul_(grad[..., None])  # softmax x upstream
            if gg is not None:
                gg += torch.bmm(w, fc)
            if gf is not None:
                gf[:, a : a + _BmmLogSumExp.CHUNK] = torch.bmm(w.transpose(1, 2), g)
        return gg, gf


def _positive_logsumexp(g: Tensor, point_feats: Tensor, positives: Tensor, use: Tensor) -> Tensor:
    """``(B, P)`` logsumexp of ``<g_u, f_i>`` over pixel u's positives i (0 where ``use``
    is False), from the few logits of the positives only: a pixel's ray holds tens of
    the N points, so the dense masked (B, P, N) pass and its gradient are not needed."""
    b, p = use.shape
    bi, pi, ni = positives.nonzero(as_tuple=True)  # row-major: grouped by (b, p)
    vals = (g[bi, pi] * point_feats[bi, ni]).sum(-1)  # (K,) the positives' logits
    group = bi * p + pi
    top = torch.full((b * p,), float("-inf"), dtype=vals.dtype, device=vals.device)
    top = top.scatter_reduce(0, group, vals.detach(), "amax", include_self=True)  # a constant shift: exact for any value
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    sums = torch.zeros(b * p, dtype=vals.dtype, device=vals.device).index_add(0, group, (vals - top[group]).exp())
    sums = sums + (~use).flatten().to(vals.dtype)  # rows without positives: log 1 = 0 (ignored, finite gradient)
    return (top + sums.log()).view(b, p)


def summed_feature_infonce(
    pixel_feats: Tensor,
    point_feats: Tensor,
    positives: Tensor,
    valid: Tensor,
    tau: float,
) -> Tensor:
    """The ablation: match each pixel to the *sum* of its positives' features.

    ``a_u = sum_{i in P(u)} f_i``; a single-positive InfoNCE over the sampled pixels
    of the same image, ``loss_u = logsumexp_v <g_u, a_v>/tau - <g_u, a_u>/tau``
    (the key bank is the other sampled pixels' aggregates). Shapes as
    :func:`multi_positive_infonce`.
    """
    _check_feats(pixel_feats, point_feats, positives, valid, tau)
    use = _used(valid, positives)  # (B, P)
    agg = torch.bmm(positives.to(point_feats.dtype), point_feats)  # (B, P, d)
    logits = torch.bmm(pixel_feats, agg.transpose(1, 2)) / tau  # (B, P, P)
    logits = logits.masked_fill(~use[:, None, :], float("-inf"))
    logits = torch.where(use[..., None], logits, torch.zeros_like(logits))  # unused rows finite
    diag = logits.diagonal(dim1=1, dim2=2)  # (B, P)
    return (logits.logsumexp(-1) - diag)[use].mean()


def oracle_feature_loss(
    pixel_feats: Tensor,
    point_feats: Tensor,
    positives: Tensor,
    valid: Tensor,
) -> Tensor:
    """Mean ``1 - cos(g_u, o_u)`` over the valid pixels, ``o_u`` the normalised mean of
    pixel u's positives' features (the "oracle" pixel feature of docs/training.md).

    A dense regression target for the 2-D encoder (how it fared: docs/training.md). The
    target is detached, so the 3-D side is not pulled toward the pixels. Shapes as
    :func:`multi_positive_infonce`.
    """
    _check_feats(pixel_feats, point_feats, positives, valid, 1.0)
    use = _used(valid, positives)  # (B, P)
    target = F.normalize(torch.bmm(positives.to(point_feats.dtype), point_feats.detach()), dim=-1)  # (B, P, d)
    cos = F.cosine_similarity(pixel_feats, target, dim=-1)  # (B, P)
    return (1.0 - cos)[use].mean()


def correspondence_loss(
    pixel_map: Tensor,
    point_feats: Tensor,
    selection: PixelSelection,
    tau: float,
    variant: str = "logsumexp",
) -> Tensor:
    """The correspondence loss of a batch.

    Args:
        pixel_map: ``(B, d, H, W)`` pixel features; point_feats: ``(B, N, d)``.
        selection: the sampled pixels (:func:`select_pixels`).
        tau: temperature. variant: ``"logsumexp"`` (eq. 1) or ``"summed"``.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    g = gather_pixel_features(pixel_map, selection.pixels)  # (B, P, d)
    fn = multi_positive_infonce if variant == "logsumexp" else summed_feature_infonce
    return fn(g, point_feats, selection.positives, selection.valid, tau)


def foreground_bce(logit: Tensor, mask: Tensor, pos_weight: float | None = None) -> Tensor:
    """Mean binary cross-entropy of the confidence head ``(B, 1, H, W)`` against the
    bone foreground ``mask`` ``(B, 1, H, W)`` in {0, 1}."""
    if logit.shape != mask.shape:
        raise ValueError(f"logit {tuple(logit.shape)} and mask {tuple(mask.shape)} shapes differ")
    weight = None if pos_weight is None else torch.tensor(pos_weight, dtype=logit.dtype, device=logit.device)
    return F.binary_cross_entropy_with_logits(logit, mask.to(logit.dtype), pos_weight=weight)


def _used(valid: Tensor, positives: Tensor) -> Tensor:
    """``(B, P)`` the valid sampled pixels with a positive; raises when there is none."""
    use = valid & positives.any(-1)
    if not bool(use.any()):
        raise ValueError("no sampled pixel has a non-empty positive set (is the bone in the image?)")
    return use


def _check_feats(pixel_feats: Tensor, point_feats: Tensor, positives: Tensor, valid: Tensor, tau: float) -> None:
    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau!r}")
    if pixel_feats.ndim != 3 or point_feats.ndim != 3:
        raise ValueError(
            f"pixel_feats (B, P, d) and point_feats (B, N, d) expected; got {tuple(pixel_feats.shape)} "
            f"and {tuple(point_feats.shape)}"
        )
    b, p, d = pixel_feats.shape
    n = point_feats.shape[1]
    if point_feats.shape != (b, n, d):
        raise ValueError(f"point_feats must be (B={b}, N, d={d}); got {tuple(point_feats.shape)}")
    if positives.shape != (b, p, n):
        raise ValueError(f"positives must be (B, P, N) = {(b, p, n)}; got {tuple(positives.shape)}")
    if valid.shape != (b, p):
        raise ValueError(f"valid must be (B, P) = {(b, p)}; got {tuple(valid.shape)}")
