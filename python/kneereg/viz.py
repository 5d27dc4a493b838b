"""Figures: embeddings as RGB, silhouette overlays, multi-panel case figures."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

__all__ = ["embedding_rgb", "silhouette_overlay", "save_case_figure", "knee_overlay", "joint_angle_figure", "BONE_COLOURS", "ANGLE_COLOURS"]


def embedding_rgb(features: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Project ``(d, H, W)`` features to RGB by PCA over the masked pixels.

    Returns ``(H, W, 3)`` float in [0, 1], black outside ``mask``.
    """
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 3:
        raise ValueError(f"features: expected (d, H, W), got shape {f.shape}")
    d, h, w = f.shape
    m = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    x = f.reshape(d, -1).T  # (H*W, d)
    sel = x[m.ravel()]
    out = np.zeros((h * w, 3))
    if len(sel) >= 3:
        mu = sel.mean(0)
        _, _, vt = np.linalg.svd(sel - mu, full_matrices=False)
        comps = vt[: min(3, len(vt))]
        y = (x - mu) @ comps.T  # (H*W, k)
        lo, hi = np.percentile(y[m.ravel()], [2, 98], axis=0)
        y = np.clip((y - lo) / np.maximum(hi - lo, 1e-12), 0, 1)
        out[:, : y.shape[1]] = y
    out[~m.ravel()] = 0
    return out.reshape(h, w, 3)


def _normalise(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64)
    lo, hi = np.percentile(a, [1, 99.5])
    return np.clip((a - lo) / max(hi - lo, 1e-12), 0, 1)


def _edges(mask: np.ndarray) -> np.ndarray:
    m = np.asarray(mask, bool)
    inner = m.copy()
    inner[1:] &= m[:-1]
    inner[:-1] &= m[1:]
    inner[:, 1:] &= m[:, :-1]
    inner[:, :-1] &= m[:, 1:]
    return m & ~inner


def silhouette_overlay(image: np.ndarray, estimate_mask: np.ndarray, truth_mask: np.ndarray | None = None) -> np.ndarray:
    """Grey ``image`` with the estimate's silhouette outline in red and the truth's in
    green: ``(H, W, 3)`` uint8."""
    g = _normalise(image)
    rgb = np.stack([g, g, g], -1)
    if truth_mask is not None:
        rgb[_edges(truth_mask)] = (0.1, 0.9, 0.2)
    rgb[_edges(estimate_mask)] = (1.0, 0.15, 0.1)
    return (rgb * 255).round().astype(np.uint8)


def write_verdict(rgb: np.ndarray, success: bool, p_success: float | None) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 with the verification verdict written in its top-left
    corner (green 'verified', red 'NOT verified', with p_success when known)."""
    import cv2

    out = np.ascontiguousarray(rgb).copy()
    text = ("verified" if success else "NOT verified") + ("" if p_success is None else f" p={p_success:.2f}")
    colour = (40, 220, 60) if success else (255, 40, 30)
    scale = max(out.shape[1] / 400.0, 0.35)
    thick = max(1, int(round(scale * 1.5)))
    org = (4, int(14 * scale) + 4)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)
    return out


def save_case_figure(path: str | os.PathLike, rows: Sequence[dict], title: str = "") -> None:
    """A grid with one row per case: input, embedding RGB, silhouette overlay.

    Each row dict holds ``image`` (H, W), ``embedding`` (H, W, 3), ``overlay``
    (H, W, 3) uint8 and ``label`` (str). Written atomically as PNG.
    """
    from .io.atomic import atomic_path

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # matplotlib is a dev extra: fall back to a plain OpenCV grid
        _save_grid_cv2(path, rows)
        return

    fig, axes = plt.subplots(len(rows), 3, figsize=(7.5, 2.6 * len(rows)), squeeze=False)
    for r, row in enumerate(rows):
        for c, (key, name) in enumerate((("image", "input DRR"), ("embedding", "2-D embedding (PCA)"), ("overlay", "estimate (red) vs truth (green)"))):
            ax = axes[r, c]
            data = row[key]
            ax.imshow(_normalise(data) if data.ndim == 2 else data, cmap="gray" if data.ndim == 2 else None)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name, fontsize=9)
        axes[r, 0].set_ylabel(row.get("label", ""), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _save_grid_cv2(path: str | os.PathLike, rows: Sequence[dict]) -> None:
    """The same grid without matplotlib: panels side by side, labels drawn by OpenCV."""
    import cv2

    from .io.atomic import atomic_path

    def rgb(a: np.ndarray) -> np.ndarray:
        a = _normalise(a) if a.ndim == 2 else np.asarray(a, dtype=np.float64) / (255.0 if a.dtype == np.uint8 else 1.0)
        a = np.repeat(a[..., None], 3, -1) if a.ndim == 2 else a
        return (np.clip(a, 0, 1) * 255).astype(np.uint8)

    lines = []
    for row in rows:
        panel = np.concatenate([rgb(row[k]) for k in ("image", "embedding", "overlay")], axis=1)
        panel = cv2.resize(panel, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
        cv2.putText(panel, row.get("label", ""), (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        lines.append(panel)
    with atomic_path(path, suffix=".png") as tmp:
        cv2.imwrite(str(tmp), np.concatenate(lines, axis=0)[..., ::-1])


def save_knee_views(path: str | os.PathLike, knees: Sequence[tuple[object, str]], title: str, sod: float = 700.0) -> None:
    """AP (row 1) and lateral (row 2) Siddon DRRs of whole knees, one column each.

    ``knees``: ``(knee, column title)`` pairs; a knee has ``hu``, ``spacing`` and
    ``origin`` (a :class:`kneereg.phantom.Knee`). Rendered on a 200x160 detector (the
    whole knee in view), shown like a radiograph; needs matplotlib (a dev extra).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .drr import render_drr
    from .geometry import Pose, Projector
    from .io.atomic import atomic_path
    from .io.ct import hu_to_mu
    from .volume import Volume

    projector = Projector(sdd=1000.0, pixel_spacing=(1.6, 1.6), shape=(200, 160))
    fig, axes = plt.subplots(2, len(knees), figsize=(2.6 * len(knees), 6.6), squeeze=False)
    for c, (knee, label) in enumerate(knees):
        vol = Volume(hu_to_mu(knee.hu), spacing=knee.spacing, origin=knee.origin)  # type: ignore[attr-defined]
        for r, (view, az) in enumerate((("AP", 0.0), ("lateral", 90.0))):
            img = render_drr(vol, Pose.canonical_view(az, sod=sod), projector)
            lo, hi = np.percentile(img, [1.0, 99.7])
            ax = axes[r, c]
            ax.imshow(np.clip((img - lo) / (hi - lo), 0, 1) ** 1.3, cmap="gray")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(label, fontsize=8)
            if c == 0:
                ax.set_ylabel(view)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


BONE_COLOURS: dict[str, tuple[float, float, float]] = {
    "femur": (1.0, 0.25, 0.15), "tibia": (0.2, 0.6, 1.0), "fibula": (1.0, 0.85, 0.1), "patella": (0.3, 0.95, 0.35),
}


def knee_overlay(image: np.ndarray, masks: dict[str, np.ndarray], verified: dict[str, bool], lines: Sequence[str] = ()) -> np.ndarray:
    """Grey ``image`` with each bone's silhouette outline in its colour
    (:data:`BONE_COLOURS`; dashed where the bone is not verified), beside a panel listing
    the bones' verdicts and ``lines`` (e.g. the joint angles): ``(H, W + panel, 3)`` uint8."""
    import cv2

    g = _normalise(image)
    rgb = np.stack([g, g, g], -1)
    h, w = g.shape
    dash = ((np.arange(h)[:, None] // 3 + np.arange(w)[None, :] // 3) % 2) == 0
    for name, m in masks.items():
        e = _edges(m)
        rgb[e & (dash | verified.get(name, False))] = BONE_COLOURS.get(name, (1.0, 1.0, 1.0))
    img = (rgb * 255).round().astype(np.uint8)
    scale = max(h / 500.0, 0.32)
    step = int(18 * scale) + 4
    panel = np.zeros((h, max(int(300 * scale), 150), 3), np.uint8)
    rows = [(f"{n}: {'verified' if verified.get(n) else 'NOT verified'}", BONE_COLOURS.get(n, (1, 1, 1))) for n in masks]
    rows += [(t, (0.9, 0.9, 0.9)) for t in lines]
    for i, (text, c) in enumerate(rows):
        cv2.putText(panel, text, (4, step * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale * 0.9, tuple(int(255 * x) for x in c), 1, cv2.LINE_AA)
    return np.concatenate([img, panel], axis=1)


# curve colours of :func:`joint_angle_figure` (RGB in [0, 1])
ANGLE_COLOURS: dict[str, tuple[float, float, float]] = {
    "flexion_deg": (0.9, 0.3, 0.2), "valgus_deg": (0.3, 0.8, 0.3), "external_rotation_deg": (0.3, 0.55, 1.0)}
_ANGLE_NAMES = {"flexion_deg": "flexion", "valgus_deg": "valgus", "external_rotation_deg": "ext. rotation"}


def _nice_range(values: np.ndarray, pad: float = 5.0) -> tuple[float, float, float]:
    """``(lo, hi, tick)`` of a y axis holding the finite ``values`` (degrees), padded
    and rounded out to a tick of 5, 10, 20, 45 or 90 deg (``(-10, 10, 5)`` with none)."""
    v = values[np.isfinite(values)]
    lo, hi = (float(v.min()) - pad, float(v.max()) + pad) if v.size else (-10.0, 10.0)
    tick = next(t for t in (5.0, 10.0, 20.0, 45.0, 90.0) if (hi - lo) / t <= 8)
    return float(np.floor(lo / tick) * tick), float(np.ceil(hi / tick) * tick), tick


def _draw_series(img: np.ndarray, v: np.ndarray, xy, colour: tuple[int, int, int], thick: int, line_type: int, dots: bool) -> None:
    """Segments between consecutive finite values of ``v`` at ``xy(i, v[i])``, broken at
    NaN; with ``dots`` a lone finite value is drawn as a dot."""
    import cv2

    v = np.asarray(v, float)
    ok = np.isfinite(v)
    for i in range(len(v)):
        if not ok[i]:
            continue
        if i + 1 < len(v) and ok[i + 1]:
            cv2.line(img, xy(i, v[i]), xy(i + 1, v[i + 1]), colour, thick, line_type)
        elif dots and (i == 0 or not ok[i - 1]):
            cv2.circle(img, xy(i, v[i]), 3, colour, -1, cv2.LINE_AA)


def joint_angle_figure(angles: dict[str, dict[str, np.ndarray]], width: int = 720, panel_height: int = 240,
                       truth: dict[str, dict[str, np.ndarray]] | None = None) -> np.ndarray:
    """The joint angles of a session over its frames (rows), one panel per joint
    (:func:`kneereg.knee.read_angles_csv`'s output): each angle a curve in
    :data:`ANGLE_COLOURS`, broken where the joint was not reported (NaN), a lone frame a
    dot; ``truth`` (same layout, e.g. a simulation's) as thin grey lines beneath.
    ``(len(angles) * panel_height, width, 3)`` uint8 RGB."""
    import cv2

    if not angles:
        raise ValueError("angles: expected at least one joint's angle series")
    left, right, top, bottom = 56, 16, 34, 30
    panels = []
    for joint, series in angles.items():
        n = max(len(v) for v in series.values())
        img = np.full((panel_height, width, 3), 255, np.uint8)
        known = (truth or {}).get(joint, {})
        lo, hi, tick = _nice_range(np.concatenate([np.asarray(v, float) for v in [*series.values(), *known.values()]]))
        x0, x1, y0, y1 = left, width - right, top, panel_height - bottom

        def xy(i: int, v: float) -> tuple[int, int]:
            x = x0 + (x1 - x0) * (i / max(n - 1, 1))
            return int(round(x)), int(round(y1 - (y1 - y0) * (v - lo) / (hi - lo)))

        for t in np.arange(lo, hi + tick / 2, tick):  # grid and y labels
            y = xy(0, float(t))[1]
            cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1)
            cv2.putText(img, f"{t:g}", (4, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
        for i in sorted({0, n - 1, *range(0, n, max(1, int(np.ceil(n / 10))))}):  # x labels: frames
            cv2.putText(img, str(i), (xy(i, lo)[0] - 4, panel_height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
        cv2.rectangle(img, (x0, y0), (x1, y1), (120, 120, 120), 1)
        cv2.putText(img, f"{joint} (deg) / frame", (x0, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for v in known.values():
            _draw_series(img, v, xy, (150, 150, 150), 1, cv2.LINE_8, dots=False)
        legend = []
        for k, v in series.items():
            c = tuple(int(255 * x) for x in ANGLE_COLOURS.get(k, (0.0, 0.0, 0.0)))
            _draw_series(img, v, xy, c, 2, cv2.LINE_AA, dots=True)
            legend.append((_ANGLE_NAMES.get(k, k), c, 2))
        if known:
            legend.append(("truth", (150, 150, 150), 1))
        lx = x1  # the legend, right-aligned on the title's line
        for name, c, thick in reversed(legend):
            lx -= cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] + 22
            cv2.line(img, (lx, 18), (lx + 16, 18), c, thick, cv2.LINE_8)
            cv2.putText(img, name, (lx + 20, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            lx -= 14
        panels.append(img)
    return np.concatenate(panels, axis=0)
