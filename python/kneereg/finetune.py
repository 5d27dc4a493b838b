"""Adapt a model to a user's X-ray system: train only its 2-D encoder on their films.

Each film is a radiograph with its pose (CT world -> camera) and the CT it shows -- a
``pose.json`` from ``kneereg register --refine`` (it names the radiograph, the CT and
its labels) or the user's own JSON with the same keys. The 3-D encoder and with it the
correspondence space stay frozen (paper 4.3): each film's CT is embedded once, and the
2-D encoder learns to map this detector's pixels into that space with the training
losses (multi-positive InfoNCE on the pixels' projected points, foreground BCE on the
bone's projection). A film pose that is off trains the encoder towards wrong matches,
so use verified registrations only (``success: true``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .geometry import Pose, Projector

__all__ = ["Film", "FinetuneConfig", "RECIPE_FALLBACK", "read_films", "recipe_settings", "film_batch", "finetune", "film_accuracy"]


@dataclass
class Film:
    """One radiograph of a CT at a known pose."""

    image: np.ndarray  # (H, W) float
    projector: Projector
    world_to_camera: np.ndarray  # (4, 4)
    ct: Any  # kneereg.io.ct.CT with labels
    source: str = "<film>"


@dataclass(frozen=True)
class FinetuneConfig:
    """Fine-tuning options. The loss and sampling settings left None are the model's own
    training recipe's (its ``meta["train_config"]``, :func:`recipe_settings`): a model
    trained against 32768 negatives drifts off when tuned against 2048."""

    steps: int = 150
    batch_size: int = 4  # films per step
    lr: float = 3.0e-4
    n_points: int | None = None
    pixels_per_image: int | None = None
    tau: float | None = None
    fg_weight: float | None = None
    seed: int = 0
    threads: int = 1


# the recipe of models saved without one (the early training defaults)
RECIPE_FALLBACK = {"n_points": 2048, "pixels_per_image": 512, "tau": 0.07, "fg_weight": 0.5, "variant": "logsumexp", "eval_points": 2048}


def recipe_settings(model: Any) -> dict[str, Any]:
    """The loss and sampling settings ``model`` was trained with (``meta["train_config"]``
    as :func:`kneereg.train.train` saves it), :data:`RECIPE_FALLBACK` where it has none."""
    tc = (getattr(model, "meta", None) or {}).get("train_config") or {}
    loss, data = tc.get("loss") or {}, tc.get("data") or {}
    found = {"n_points": data.get("n_points"), "pixels_per_image": loss.get("pixels_per_image"), "tau": loss.get("tau"),
             "fg_weight": loss.get("fg_weight"), "variant": loss.get("variant"), "eval_points": tc.get("eval_points")}
    return {k: (RECIPE_FALLBACK[k] if v is None else v) for k, v in found.items()}


def _resolved(cfg: FinetuneConfig, model: Any) -> FinetuneConfig:
    """``cfg`` with its None settings taken from the model's recipe."""
    recipe = recipe_settings(model)
    return replace(cfg, **{k: recipe[k] for k in ("n_points", "pixels_per_image", "tau", "fg_weight") if getattr(cfg, k) is None})


def read_films(directory: str | Path, bone: str) -> list[Film]:
    """Every ``*.json`` in ``directory`` that holds a pose (``matrix``), a radiograph
    (``radiographs[0]`` or ``radiograph``), a ``ct`` and its ``labels``; relative paths are
    taken from the JSON's folder. Registrations of another bone, and unverified ones
    (``unverified_matrix`` only), are skipped with a note."""
    from .io.ct import load_ct
    from .io.xray import read_radiograph

    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such directory")
    films, cts = [], {}
    for path in sorted(d.glob("*.json")):
        try:
            doc = json.loads(path.read_text())
        except ValueError as e:
            raise ValueError(f"{path}: not JSON ({e})") from None
        if not isinstance(doc, dict) or "matrix" not in doc:
            print(f"kneereg finetune: skipping {path.name} (no verified \"matrix\")")
            continue
        if doc.get("bone", bone) != bone:
            print(f"kneereg finetune: skipping {path.name} (a {doc['bone']} registration)")
            continue
        missing = [k for k in ("ct", "labels") if not doc.get(k)]
        rad = (doc.get("radiographs") or [doc.get("radiograph")])[0]
        if missing or not rad:
            raise ValueError(f"{path}: expected keys radiograph(s), ct, labels and matrix; missing {missing or ['radiograph']}")

        def here(p: str) -> Path:
            q = Path(p)
            return q if q.is_absolute() else (path.parent / q)

        key = (str(here(doc["ct"])), str(here(doc["labels"])))
        if key not in cts:
            cts[key] = load_ct(*key)
        proj = Projector.from_dict(doc["projectors"][0]) if doc.get("projectors") else None
        r = read_radiograph(here(rad), proj)
        m = np.asarray(doc["matrix"], dtype=np.float64)
        Pose.from_matrix(m)  # validates
        films.append(Film(r.image, r.projector, m, cts[key], str(path)))
    if not films:
        raise ValueError(f"{d}: no film JSON with a verified pose of the {bone}")
    return films


class _Prepared:
    """A film's frozen CT side: the prepared bone, its point pool and 3-D feature grid."""

    def __init__(self, model: Any, film: Film, bone: str, pool: int = 20000) -> None:  # pool: >= the points drawn per step
        from .labels import sample_points

        ct = film.ct
        self.sample, self.grid_feat = model.prepare_ct(ct.hu, ct.labels, ct.spacing, ct.origin, bone)
        self.pool = sample_points(self.sample.volume, pool, seed=0).astype(np.float32)
        # prepared bone frame -> camera
        self.pose = film.world_to_camera @ ct.bone_to_world @ self.sample.bone_to_ct()


def film_batch(model: Any, prepared: Sequence[_Prepared], films: Sequence[Film], cfg: FinetuneConfig, rng: np.random.Generator) -> dict:
    """One batch in the training layout (``kneereg.data.dataset.collate``) plus the
    frozen point features ``f`` (B, N, d)."""
    import torch

    from .data.dataset import concat_csr
    from .drr import render_drr
    from .labels import positive_sets, project_points

    cfg = _resolved(cfg, model)
    feats, samples = [], []
    for b, (p, film) in enumerate(zip(prepared, films)):
        pick = np.sort(rng.choice(len(p.pool), size=min(int(cfg.n_points or 0), len(p.pool)), replace=False))
        points = np.ascontiguousarray(p.pool[pick])
        uv, _, pixel = project_points(points, p.pose, film.projector)
        indptr, indices = positive_sets(points, p.pose, film.projector)
        mask = render_drr(p.sample.volume, p.pose, film.projector) > 0.05
        with torch.no_grad():
            feats.append(model.point_features(p.grid_feat, torch.from_numpy(points)[None])[0])
        samples.append({"drr": torch.from_numpy(np.ascontiguousarray(film.image, dtype=np.float32))[None, None],
                        "mask": torch.from_numpy(mask.astype(np.float32))[None, None],
                        "indptr": torch.from_numpy(np.asarray(indptr, np.int64)), "indices": torch.from_numpy(np.asarray(indices, np.int64)),
                        "uv": torch.from_numpy(np.asarray(uv, np.float32))[None], "n": len(points)})
    n = samples[0]["n"]
    indptr, indices = concat_csr([s["indptr"] for s in samples], [s["indices"] for s in samples], n)
    return {"drr": torch.cat([s["drr"] for s in samples]), "mask": torch.cat([s["mask"] for s in samples]),
            "indptr": indptr, "indices": indices, "uv": torch.cat([s["uv"] for s in samples]),
            "f": torch.stack(feats), "n": n}


def film_accuracy(model: Any, films: Sequence[Film], bone: str, threshold_px: float = 3.0, seed: int = 1) -> float:
    """Correspondence accuracy (< ``threshold_px``, the training metric) on ``films``:
    the share of the bone's projected pixels whose best-matching point projects near them."""
    import torch

    from .train import view_accuracy

    model.eval()
    cfg = _resolved(FinetuneConfig(seed=seed, n_points=int(recipe_settings(model)["eval_points"])), model)  # the training's validation points
    rng = np.random.default_rng(seed)
    correct = total = 0
    with torch.no_grad():
        for film in films:
            p = _Prepared(model, film, bone)
            batch = film_batch(model, [p], [film], cfg, rng)
            g, _ = model.encode_image(batch["drr"])
            c, m = view_accuracy(g[0], batch["f"][0], batch["uv"][0], batch["mask"][0, 0] > 0.5, threshold_px)
            correct += c
            total += m
    return correct / max(total, 1)


def finetune(model: Any, films: Sequence[Film], cfg: FinetuneConfig = FinetuneConfig(), progress: Callable[[int, float], None] | None = None) -> Any:
    """Train ``model``'s 2-D encoder (in place) on ``films``; the 3-D encoder is frozen.
    Returns the model; ``progress(step, loss)`` is called every 10 steps."""
    import torch

    from .losses import correspondence_loss, foreground_bce, select_pixels

    if not films:
        raise ValueError("finetune: no films")
    cfg = _resolved(cfg, model)
    variant = str(recipe_settings(model)["variant"])
    if cfg.steps < 1 or cfg.batch_size < 1:
        raise ValueError(f"finetune: steps and batch_size must be >= 1, got {cfg.steps}, {cfg.batch_size}")
    old_threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        bone = str(model.config.bone)
        model.eval()
        prepared = [_Prepared(model, f, bone, pool=max(20000, 2 * int(cfg.n_points or 0))) for f in films]
        for p in model.encoder3d.parameters():
            p.requires_grad_(False)
        model.encoder2d.train()
        opt = torch.optim.AdamW(model.encoder2d.parameters(), lr=cfg.lr)
        rng = np.random.default_rng(cfg.seed)
        gen = torch.Generator().manual_seed(cfg.seed)
        for step in range(cfg.steps):
            pick = rng.choice(len(films), size=min(cfg.batch_size, len(films)), replace=False)
            batch = film_batch(model, [prepared[i] for i in pick], [films[i] for i in pick], cfg, rng)
            b, _, h, w = batch["drr"].shape
            sel = select_pixels(batch["indptr"], batch["indices"], b, h * w, batch["n"], int(cfg.pixels_per_image or 0), gen)
            g, logit = model.encode_image(batch["drr"])
            loss = correspondence_loss(g, batch["f"], sel, float(cfg.tau or 0), variant) + float(cfg.fg_weight or 0) * foreground_bce(logit, batch["mask"])
            if not torch.isfinite(loss):
                raise FloatingPointError(f"finetune: non-finite loss at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if progress is not None and ((step + 1) % 10 == 0 or step + 1 == cfg.steps):
                progress(step + 1, float(loss))
        for p in model.encoder3d.parameters():
            p.requires_grad_(True)
        model.eval()
        return model
    finally:
        torch.set_num_threads(old_threads)


def add_finetune_parser(sub) -> None:
    """``kneereg finetune``: adapt a model's 2-D encoder to a user's films."""
    p = sub.add_parser("finetune", help="adapt a model to your X-ray system: train its 2-D encoder on your registered films")
    p.add_argument("--model", required=True, help="model file (e.g. python/kneereg/assets/models/femur.pt)")
    p.add_argument("--films", required=True, help="directory of film JSONs (pose.json of kneereg register --refine: matrix, radiographs, ct, labels)")
    p.add_argument("--out", required=True, help="the adapted model file")
    p.add_argument("--steps", type=int, default=FinetuneConfig.steps)
    p.add_argument("--lr", type=float, default=FinetuneConfig.lr)
    p.add_argument("--batch-size", type=int, default=FinetuneConfig.batch_size)
    p.set_defaults(func=_finetune_main)


def _finetune_main(a) -> int:
    from .io.atomic import atomic_path
    from .models.model import CorrespondenceModel

    model = CorrespondenceModel.load(a.model)
    films = read_films(a.films, str(model.config.bone))
    t0 = time.perf_counter()
    cfg = FinetuneConfig(steps=a.steps, lr=a.lr, batch_size=a.batch_size)
    finetune(model, films, cfg, progress=lambda s, loss: print(f"step {s}/{cfg.steps}: loss {loss:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True))
    meta = dict(model.meta) if getattr(model, "meta", None) else {}
    with atomic_path(a.out, suffix=".pt") as tmp:
        model.save(tmp, **{**meta, "finetuned_on": [f.source for f in films], "finetune": vars(_resolved(cfg, model))})
    print(f"fine-tuned the 2-D encoder on {len(films)} films in {time.perf_counter() - t0:.0f} s; wrote {a.out}")
    return 0
