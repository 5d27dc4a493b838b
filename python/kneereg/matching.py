"""Registration, stage 1: embed a radiograph and match its confident pixels to the
CT's points in feature space (a mixin of :class:`kneereg.register.Registrar`)."""

from __future__ import annotations

import numpy as np
import torch

from . import _core
from .geometry import Projector
from .outcome import PreparedCT

__all__ = ["Matching"]


class Matching:
    """The image side: 2-D encoder, confident pixels, nearest CT point per pixel."""

    def match(self, image: np.ndarray, projector: Projector, ct: PreparedCT,
              min_confidence: float | None = None, max_pixels: int | None = None) -> dict:
        """Embed one radiograph and match its confident pixels to the CT's points.

        ``min_confidence`` / ``max_pixels`` override the registrar's for this call
        (e.g. every pixel of the image for a label transfer: 0 and ``H * W``).

        Returns a dict with ``uv`` ``(M, 2)``, ``points`` ``(M, 3)``, ``weights`` ``(M,)``
        (foreground probability x match softness), ``point_index`` ``(M,)`` and
        ``pixel_features`` ``(d, H, W)``, ``confidence`` ``(H, W)``.
        """
        img = np.asarray(image, dtype=np.float32)
        if img.shape != projector.shape:
            raise ValueError(f"image: shape {img.shape} differs from the projector's {projector.shape}")
        if not np.isfinite(img).all():
            raise ValueError("image: contains NaN or inf")
        with torch.no_grad(), self._torch_threads():
            return self._match(img, projector, ct,
                               self.match_options.min_confidence if min_confidence is None else float(min_confidence),
                               self.match_options.max_pixels if max_pixels is None else int(max_pixels))

    def _match(self, img: np.ndarray, projector: Projector, ct: PreparedCT, min_confidence: float, max_pixels: int) -> dict:
        g, logit = self.model.encode_image(torch.from_numpy(img)[None, None].to(self.device))  # (1, d, H, W), (1, 1, H, W)
        conf = torch.sigmoid(logit[0, 0])  # (H, W)
        flat = conf.flatten()
        cand = torch.nonzero(flat > min_confidence).flatten() if min_confidence > 0 else torch.arange(flat.numel())
        if cand.numel() > max_pixels:
            cand = cand[torch.topk(flat[cand], max_pixels).indices]
        feats = g[0].flatten(1)[:, cand].T  # (P, d)
        mutual = self.match_options.matching == "mutual" and cand.numel() > 0
        if feats.device.type == "cpu":
            # fused matmul + argmax in the Rust core: no (P, N) similarity matrix
            b, _, bk = _core.match_features(np.ascontiguousarray(feats.numpy(), dtype=np.float32), np.ascontiguousarray(ct.features, dtype=np.float32), mutual)
            best = torch.from_numpy(b)
            back = None if bk is None else torch.from_numpy(bk)
        else:
            sim = feats @ torch.from_numpy(ct.features).to(feats).T  # (P, N)
            best = sim.argmax(1)  # (P,)
            back = sim.argmax(0) if mutual else None  # (N,) each point's best candidate pixel
        keep = torch.ones_like(best, dtype=torch.bool)
        w = projector.width
        if mutual and back is not None:
            q = cand[back[best]]  # the pixel the chosen point prefers
            du = (q % w - cand % w).float()
            dv = (q // w - cand // w).float()
            keep = du * du + dv * dv <= self.match_options.mutual_radius_px**2
        cand, best = cand[keep], best[keep]
        uv = torch.stack([cand % w, cand // w], 1).cpu().numpy().astype(np.float64)
        idx = best.cpu().numpy()
        return {
            "uv": uv,
            "points": ct.points[idx].astype(np.float64),
            "weights": flat[cand].cpu().numpy().astype(np.float64),
            "point_index": idx,
            "pixel_features": g[0].cpu().numpy(),
            "confidence": conf.cpu().numpy(),
        }
