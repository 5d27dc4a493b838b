"""Training: one explicit loop, single process or DDP under ``torchrun``.

Python API first::

    from kneereg.train import TrainConfig, train
    result = train(TrainConfig(bone="femur", steps=500, out_dir="runs/femur"))

and the command ``kneereg train --config configs/train-femur.yaml [--resume]
[key=value ...]`` (dotted keys reach nested sections: ``model.feature_dim=32``,
``data.patients=64``, ``loss.tau=0.05``).

Per step: a batch of DRRs with their positive sets (:mod:`kneereg.data.dataset`);
the model embeds the bones' grids (one 3-D pass per distinct patient) and the
images; the loss is the multi-positive InfoNCE (eq. 1) on ``loss.pixels_per_image``
sampled pixels per image plus ``loss.fg_weight`` x a foreground BCE for the
confidence head; AdamW with linear warm-up and cosine decay; bf16 autocast on
GPU only.

**Correspondence accuracy (held-out evaluation)**, exactly: for every held-out view
(``eval_views`` fixed poses per validation patient, no augmentation), for every
pixel ``p`` inside the bone mask (rays that cross the bone), take the point
``i* = argmax_i <g_p, f_i>`` among the view's ``N`` sampled bone points, project it
with the *true* pose to ``uv_{i*}`` and count ``p`` correct when
``|uv_{i*} - (u_p, v_p)| <= 3`` px. Accuracy = correct / mask pixels, pooled over
all views. ``chance`` is the same quantity for a matcher that picks a random
point (the mean over mask pixels of the share of points within 3 px).

**Reproducibility**: the data stream is a function of ``(seed, rank, batch)`` and
the pixel sampling of ``(seed, rank, step)``; checkpoints hold model, optimizer,
scheduler, step, config, data split and RNG states, so ``resume=True`` continues
a killed run exactly (same batches, same weights as an uninterrupted run).
Checkpoints are written atomically (temporary file + ``os.replace``) every
``ckpt_every`` steps as ``checkpoints/step_XXXXXXX.pt``, ``last.pt`` pointing at
the newest. Metrics go to ``train.csv`` / ``eval.csv`` (and TensorBoard when it
is installed). Under DDP only rank 0 writes; training patients are sharded
across ranks, and each rank draws its own sample stream.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import random
import signal
import sys
import time
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor

from .data.dataset import DataConfig, DrrDataset, make_loader, prepare_patients, split_patients
from .losses import VARIANTS, correspondence_loss, foreground_bce, gather_pixel_features, oracle_feature_loss, select_pixels
from .models.model import _NEUTRAL, CorrespondenceModel, ModelConfig, atomic_torch_save

CKPT_FORMAT = "kneereg-train-v1"


@dataclass
class OptimConfig:
    lr: float = 3e-3  # peak AdamW learning rate
    weight_decay: float = 1e-4  # on weights of rank >= 2 (not norms, not biases)
    betas: tuple[float, float] = (0.9, 0.99)
    warmup_steps: int = 100  # linear warm-up from 0
    min_lr_ratio: float = 0.05  # cosine decays to lr * this at the last step
    grad_clip: float = 1.0  # max global gradient norm (0: off)


@dataclass
class LossConfig:
    tau: float = 0.07  # InfoNCE temperature
    pixels_per_image: int = 512  # P: sampled pixels with a non-empty positive set per image
    variant: str = "logsumexp"  # logsumexp (eq. 1) | summed (the ablation)
    fg_weight: float = 0.5  # weight of the foreground BCE of the confidence head
    oracle_weight: float = 0.0  # weight of the oracle-feature cosine term (losses.oracle_feature_loss; 0: off)


@dataclass
class TrainConfig:
    """Everything a run needs; saved in every checkpoint (defaults: a femur model
    small enough for 2 CPU cores)."""

    bone: str = "femur"  # femur | tibia | fibula | patella | knee
    out_dir: str = "runs/femur"  # checkpoints, CSV logs, TensorBoard
    steps: int = 1500  # optimizer steps
    batch_size: int = 4  # samples per step per rank (multiple of data.views_per_volume)
    seed: int = 0  # model init, data stream and pixel sampling
    log_every: int = 10  # steps between CSV rows / progress-bar updates
    eval_every: int = 250  # steps between held-out evaluations (0: only at the end)
    eval_views: int = 8  # fixed views per held-out patient
    eval_points: int = 0  # points per validation view (0: data.n_points); fixed, runs with other n_points compare
    ckpt_every: int = 250  # steps between checkpoints (the last step always saves)
    keep_checkpoints: int = 0  # keep only the newest k step checkpoints (0: keep all)
    resume: bool = False  # continue from out_dir/last.pt
    init: str = ""  # start from this model file's weights (fine-tuning; grid size/spacing may differ)
    freeze: tuple[str, ...] = ()  # parameter-name prefixes held at their start values, e.g. encoder3d
    device: str = "auto"  # auto (cuda if available) | cpu | cuda | cuda:N
    amp: bool = True  # bf16 autocast, GPU only
    threads: int = 0  # torch CPU threads (0: torch's default)
    progress: bool = True  # tqdm bar on rank 0
    tensorboard: bool = True  # also log to TensorBoard when it is installed
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=lambda: DataConfig(num_workers=1))
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        for name, cls in (("model", ModelConfig), ("data", DataConfig), ("optim", OptimConfig), ("loss", LossConfig)):
            if isinstance(getattr(self, name), dict):
                setattr(self, name, from_dict(cls, getattr(self, name), prefix=name + "."))
        if self.eval_points < 0:
            raise ValueError(f"eval_points must be >= 0 (0: data.n_points), got {self.eval_points!r}")
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps!r}")
        if self.batch_size < 1 or self.batch_size % self.data.views_per_volume:
            raise ValueError(
                f"batch_size ({self.batch_size}) must be a positive multiple of data.views_per_volume ({self.data.views_per_volume})"
            )
        if self.loss.variant not in VARIANTS:
            raise ValueError(f"loss.variant must be one of {VARIANTS}, got {self.loss.variant!r}")
        if not self.loss.tau > 0:
            raise ValueError(f"loss.tau must be > 0, got {self.loss.tau!r}")
        if not self.loss.oracle_weight >= 0:
            raise ValueError(f"loss.oracle_weight must be >= 0, got {self.loss.oracle_weight!r}")
        if self.data.image_size % 2**self.model.depth2d:
            raise ValueError(
                f"data.image_size ({self.data.image_size}) must be divisible by 2**model.depth2d ({2**self.model.depth2d})"
            )
        self.model.bone = self.bone

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------- config I/O


def from_dict(cls: type, d: dict[str, Any], prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a nested dict; unknown keys are a ValueError."""
    if not isinstance(d, dict):
        raise ValueError(f"config section {prefix.rstrip('.') or '<root>'} must be a mapping, got {d!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"unknown config key(s) {[prefix + k for k in unknown]}; valid: {[prefix + k for k in fields]}")
    kw: dict[str, Any] = {}
    for k, v in d.items():
        t = hints[k]
        if dataclasses.is_dataclass(t) and isinstance(v, dict):
            kw[k] = from_dict(t, v, prefix + k + ".")
        else:
            kw[k] = _coerce(v, t, prefix + k)
    return cls(**kw)


def _coerce(value: Any, t: Any, key: str) -> Any:
    """Check/convert a config value to its field type (YAML reads ``3e-3`` as text)."""
    origin = typing.get_origin(t)
    args = typing.get_args(t)
    if origin is typing.Union or type(t).__name__ == "UnionType":  # e.g. str | None
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if errors else f"config key {key}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config key {key}: expected a list, got {value!r}")
        inner = args[0] if args else Any
        return tuple(_coerce(x, inner, key) for x in value)
    if origin is dict or t is dict:
        if not isinstance(value, dict):
            raise ValueError(f"config key {key}: expected a mapping, got {value!r}")
        return value
    if t is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "1", "0"):
            return value.lower() in ("true", "yes", "1")
        raise ValueError(f"config key {key}: expected true/false, got {value!r}")
    if t is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)) or (isinstance(value, str) and not value.strip().lstrip("-").isdigit()):
            raise ValueError(f"config key {key}: expected an integer, got {value!r}")
        return int(value)
    if t is float:
        try:
            if isinstance(value, bool):
                raise TypeError
            return float(value)
        except (TypeError, ValueError):
            raise ValueError(f"config key {key}: expected a number, got {value!r}") from None
    if t is str:
        if not isinstance(value, str):
            raise ValueError(f"config key {key}: expected text, got {value!r}")
        return value
    return value


def apply_overrides(d: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``key=value`` strings (dotted keys for nested sections; values parsed as YAML)."""
    import yaml

    d = json.loads(json.dumps(d))  # deep copy
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw != "" else ""
        node = d
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {item!r}: {p} is not a section")
        node[parts[-1]] = value
    return d


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, section by section (nested mappings merge, other values replace)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_config(p: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A config file as a dict, its ``base:`` (a file path relative to it) merged under it."""
    import yaml

    if not p.is_file():
        raise FileNotFoundError(f"config file not found: {p}")
    if p.resolve() in seen:
        raise ValueError(f"{p}: config bases form a cycle ({' -> '.join(str(s) for s in seen)})")
    d = yaml.safe_load(p.read_text()) or {}
    if not isinstance(d, dict):
        raise ValueError(f"{p}: a config must be a mapping of keys, got {type(d).__name__}")
    base = d.pop("base", None)
    if base is None:
        return d
    if not isinstance(base, str):
        raise ValueError(f"{p}: base must be a config file path, got {base!r}")
    return _merge(_read_config(p.parent / base, (*seen, p.resolve())), d)


def load_config(path: str | os.PathLike[str] | None = None, overrides: Sequence[str] = ()) -> TrainConfig:
    """A :class:`TrainConfig` from a YAML (or JSON) file plus ``key=value`` overrides.

    A file may start from another: ``base: train-femur-real.yaml`` (relative to the
    file) reads that one first and lets this file's keys replace its values."""
    d = _read_config(Path(path)) if path is not None else {}
    d = apply_overrides(d, overrides)
    return from_dict(TrainConfig, d)


# ----------------------------------------------------------------------------- helpers


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_kind: str) -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _device(cfg: TrainConfig, local_rank: int) -> torch.device:
    if cfg.device == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    dev = torch.device(cfg.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r} but CUDA is not available")
    return dev


def lr_lambda(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warm-up to 1 over ``warmup`` steps, then cosine down to ``min_ratio``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _freeze(model: torch.nn.Module, prefixes: Sequence[str]) -> None:
    """Stop the gradient of every parameter whose name starts with one of ``prefixes``
    (so a fixed 3-D embedding costs one forward pass and no backward)."""
    names = [n for n, _ in model.named_parameters()]
    for pre in prefixes:
        if not any(n.startswith(pre) for n in names):
            tops = sorted({n.split(".")[0] for n in names})
            raise ValueError(f"freeze: no parameter name starts with {pre!r} (the model's modules: {tops})")
    for n, p in model.named_parameters():
        if any(n.startswith(pre) for pre in prefixes):
            p.requires_grad_(False)


def _param_groups(model: torch.nn.Module, wd: float) -> list[dict[str, Any]]:
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    rest = [p for p in params if p.ndim < 2]
    return [{"params": decay, "weight_decay": wd}, {"params": rest, "weight_decay": 0.0}]


def _to(batch: dict[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _step_generator(seed: int, rank: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + rank * 7919 + step) % (2**63))


def batch_accuracy(pixel_map: Tensor, point_feats: Tensor, pixels: Tensor, valid: Tensor, uv: Tensor, width: int, threshold: float = 3.0) -> Tensor:
    """Share of sampled pixels whose best-matching point projects within ``threshold`` px.

    ``pixel_map`` (B, d, H, W), ``point_feats`` (B, N, d), ``pixels``/``valid`` (B, P),
    ``uv`` (B, N, 2) true projections.
    """
    g = gather_pixel_features(pixel_map, pixels)  # (B, P, d)
    best = torch.bmm(g, point_feats.transpose(1, 2)).argmax(-1)  # (B, P)
    pred = uv.gather(1, best[..., None].expand(-1, -1, 2))  # (B, P, 2)
    pix = torch.stack([pixels % width, pixels // width], -1).to(uv.dtype)  # (B, P, 2) (u, v)
    ok = ((pred - pix).norm(dim=-1) <= threshold) & valid  # (B, P)
    return ok.sum().float() / valid.sum().clamp(min=1)


@torch.no_grad()
def view_accuracy(g: torch.Tensor, f: torch.Tensor, uv: torch.Tensor, mask: torch.Tensor, threshold: float = 3.0) -> tuple[int, int]:
    """Correct and total bone pixels of one view: a ``mask`` pixel of the ``(d, H, W)``
    pixel features ``g`` is correct when its best-matching point of ``f`` ``(N, d)``
    projects (``uv`` ``(N, 2)``) within ``threshold`` pixels of it."""
    w = g.shape[-1]
    pix = mask.flatten().nonzero().flatten()  # (M,)
    if pix.numel() == 0:
        return 0, 0
    best = (g.flatten(1)[:, pix].T @ f.T).argmax(-1)  # (M,)
    puv = torch.stack([pix % w, pix // w], -1).to(uv.dtype)  # (M, 2)
    return int(((uv[best] - puv).norm(dim=-1) <= threshold).sum()), int(pix.numel())


def evaluate(model: CorrespondenceModel, loader: Any, device: torch.device, threshold: float = 3.0) -> dict[str, float]:
    """Held-out correspondence accuracy (see the module docstring), its chance
    level, and the confidence head's foreground IoU."""
    model.eval()
    correct = total = 0
    chance_sum = 0.0
    inter = union = 0.0
    for batch in loader:
        batch = _to(batch, device)
        g, logit, f = model(batch["volume"], batch["points"], batch["volume_index"], batch["drr"])
        g, f = g.float(), f.float()
        b, d, h, w = g.shape
        uv = batch["uv"]  # (B, N, 2)
        mask = batch["mask"][:, 0] > 0.5  # (B, H, W)
        for i in range(b):  # per view: (M, N) similarities for its M mask pixels
            c, m = view_accuracy(g[i], f[i], uv[i], mask[i], threshold)
            if m == 0:
                continue
            correct += c
            total += m
            pix = mask[i].flatten().nonzero().flatten()  # (M,)
            puv = torch.stack([pix % w, pix // w], -1).to(uv.dtype)  # (M, 2)
            near = (torch.cdist(puv, uv[i]) <= threshold).float().mean(-1)  # (M,) share of points near p
            chance_sum += float(near.sum())
        fg = logit[:, 0] > 0  # (B, H, W)
        inter += float((fg & mask).sum())
        union += float((fg | mask).sum())
    model.train()
    return {
        "val_acc": correct / max(total, 1),
        "val_chance": chance_sum / max(total, 1),
        "val_fg_iou": inter / max(union, 1.0),
        "val_pixels": float(total),
    }


class _Logger:
    """CSV (+ optional TensorBoard) writer on rank 0; truncates rows past ``resume_step``."""

    def __init__(self, out: Path, enabled: bool, tensorboard: bool, resume_step: int | None) -> None:
        self.enabled = enabled
        self.out = out
        self.tb = None
        if not enabled:
            return
        for name in ("train.csv", "eval.csv"):
            p = out / name
            if resume_step is not None and p.exists():
                rows = list(csv.DictReader(p.open()))
                keep = [r for r in rows if int(r["step"]) <= resume_step]
                if rows:
                    with p.open("w", newline="") as fh:
                        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
                        wr.writeheader()
                        wr.writerows(keep)
            elif resume_step is None and p.exists():
                p.unlink()
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tb"), purge_step=resume_step)
            except Exception:  # tensorboard not installed: CSV only
                self.tb = None

    def log(self, name: str, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        p = self.out / f"{name}.csv"
        row = {"step": step, **{k: (round(v, 6) if isinstance(v, float) else v) for k, v in values.items()}}
        new = not p.exists()
        with p.open("a", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=list(row))
            if new:
                wr.writeheader()
            wr.writerow(row)
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(f"{name}/{k}", v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _checkpoint_paths(out: Path) -> list[Path]:
    return sorted((out / "checkpoints").glob("step_*.pt"))


def _save_checkpoint(out: Path, step: int, state: dict[str, Any], keep: int) -> Path:
    ckdir = out / "checkpoints"
    path = ckdir / f"step_{step:07d}.pt"
    atomic_torch_save(state, path)
    tmp = out / "last.pt.tmp"
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(path, tmp)  # last.pt: a hard link to the newest checkpoint, swapped atomically
    except OSError:
        atomic_torch_save(state, tmp)
    os.replace(tmp, out / "last.pt")
    if keep > 0:
        for old in _checkpoint_paths(out)[:-keep]:
            old.unlink(missing_ok=True)
    return path


def _sigterm_as_exit() -> Any:
    """Make SIGTERM raise SystemExit in the main thread; returns the old handler (None
    off the main thread, where handlers cannot be set)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    return signal.signal(signal.SIGTERM, handler)


def _rng_state() -> dict[str, Any]:
    st: dict[str, Any] = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


# ----------------------------------------------------------------------------- the loop


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Train (or resume) a correspondence model; returns a summary dict:

    ``step``, ``loss`` (last logged), ``acc`` (last logged batch accuracy), ``eval``
    (last held-out metrics), ``checkpoint`` (path of the newest), ``split``,
    ``samples_per_s`` (training throughput over the run), and ``model`` (the
    trained, unwrapped :class:`CorrespondenceModel`).
    """
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    kind = "cuda" if (cfg.device == "auto" and torch.cuda.is_available()) or cfg.device.startswith("cuda") else "cpu"
    di = _init_distributed(kind)
    device = _device(cfg, di.local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    out = Path(cfg.out_dir)

    # -- resume point --
    ckpt: dict[str, Any] | None = None
    last = out / "last.pt"
    if cfg.resume:
        cand = last if last.exists() else (_checkpoint_paths(out)[-1] if _checkpoint_paths(out) else None)
        if cand is not None:
            ckpt = torch.load(cand, map_location="cpu", weights_only=False)
            if ckpt.get("format") != CKPT_FORMAT:
                raise ValueError(f"{cand}: not a kneereg training checkpoint")
            # fields added after the checkpoint was written mean "as before" there
            saved_model = {**{k: v for k, v in _NEUTRAL.items() if k not in ckpt["config"]["model"]}, **ckpt["config"]["model"]}
            if saved_model != dataclasses.asdict(cfg.model):
                diff = {k: (saved_model.get(k), v) for k, v in dataclasses.asdict(cfg.model).items() if saved_model.get(k) != v}
                raise ValueError(f"resume: model config differs from the checkpoint's {cand}: {diff}")
    elif _checkpoint_paths(out):
        raise ValueError(f"{out} already holds checkpoints; pass resume=True (--resume) or choose another out_dir")

    # -- data --
    split = split_patients(cfg.data)
    if ckpt is not None and ckpt["split"] != split:
        raise ValueError(f"resume: data split differs from the checkpoint's ({ckpt['split']} vs {split})")
    if len(split["train"]) < di.world:
        raise ValueError(f"{len(split['train'])} training patients cannot be sharded over {di.world} ranks")
    mc = cfg.model
    if di.main:
        prepare_patients(cfg.data, split["train"] + split["val"], cfg.bone, mc.grid_size, mc.grid_spacing, progress=cfg.progress)
    if di.world > 1:
        dist.barrier()
    train_dirs = prepare_patients(cfg.data, split["train"], cfg.bone, mc.grid_size, mc.grid_spacing, progress=False)
    val_dirs = prepare_patients(cfg.data, split["val"], cfg.bone, mc.grid_size, mc.grid_spacing, progress=False)
    if ckpt is not None and "patient_dirs" in ckpt:
        # the exact prepared patients of the interrupted run (the phantom code may have changed since)
        old = {k: [Path(p) for p in v] for k, v in ckpt["patient_dirs"].items()}
        if all((p / "meta.json").exists() for v in old.values() for p in v):
            train_dirs, val_dirs = old["train"], old["val"]
        elif di.main:
            print("resume: prepared patients of the checkpoint are gone; using freshly prepared ones", file=sys.stderr)
    patient_dirs = {"train": [str(p) for p in train_dirs], "val": [str(p) for p in val_dirs]}
    start = int(ckpt["step"]) if ckpt else 0
    train_set = DrrDataset(train_dirs[di.rank :: di.world], cfg.data, cfg.batch_size, seed=cfg.seed, rank=di.rank, start_batch=start)
    loader = make_loader(train_set, cfg.data.num_workers)
    val_loader = None
    if di.main and val_dirs:
        n_eval = len(val_dirs) * cfg.eval_views
        val_data = dataclasses.replace(cfg.data, n_points=cfg.eval_points or cfg.data.n_points)
        val_set = DrrDataset(
            val_dirs, val_data, cfg.data.views_per_volume, seed=cfg.seed + 7777, num_batches=max(1, n_eval // cfg.data.views_per_volume),
            augment=False, order="cycle",
        )
        val_loader = make_loader(val_set, 0)

    # -- model and optimizer --
    torch.manual_seed(cfg.seed)
    model = CorrespondenceModel(mc).to(device)
    # the 2-D encoder's convolutions run channels-last (as the 3-D encoder's do): on the
    # CPU its forward + backward take about half the time (benchmarks/results/train.md)
    model.encoder2d.to(memory_format=torch.channels_last)
    _freeze(model, cfg.freeze)
    opt = torch.optim.AdamW(_param_groups(model, cfg.optim.weight_decay), lr=cfg.optim.lr, betas=cfg.optim.betas)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_lambda(s, cfg.optim.warmup_steps, cfg.steps, cfg.optim.min_lr_ratio)
    )
    if ckpt is None and cfg.init:
        _init_weights(model, cfg.init)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        _set_rng_state(ckpt["rng"])
    net: torch.nn.Module = model
    if di.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    amp = cfg.amp and device.type == "cuda"
    logger = _Logger(out, di.main, cfg.tensorboard, start if ckpt else None)
    if di.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "split": split}, indent=1))

    def state(step: int, metrics: dict[str, float]) -> dict[str, Any]:
        return {
            "format": CKPT_FORMAT,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "step": step,
            "config": cfg.to_dict(),
            "split": split,
            "patient_dirs": patient_dirs,
            "rng": _rng_state(),
            "metrics": metrics,
            "world_size": di.world,
        }

    bar = None
    if di.main and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.bone}", unit="step", dynamic_ncols=True)
    hw = cfg.data.image_size**2
    eval_metrics: dict[str, float] = dict(ckpt.get("metrics", {})) if ckpt else {}
    last_path = str(last) if ckpt else None
    logged: dict[str, float] = {}
    t_window, n_window, t_data = time.perf_counter(), 0, 0.0
    t_run, n_run = time.perf_counter(), 0
    acc_sum = loss_sum = corr_sum = fg_sum = 0.0
    it = iter(loader)
    model.train()
    # a kill (SIGTERM) unwinds like Ctrl-C, so the loader's workers are shut down
    # below instead of living on under the forkserver (the newest checkpoint stays)
    old_term = _sigterm_as_exit()
    try:
        for step in range(start, cfg.steps):
            t0 = time.perf_counter()
            batch = _to(next(it), device)
            batch["drr"] = batch["drr"].contiguous(memory_format=torch.channels_last)
            t_data += time.perf_counter() - t0
            b = batch["drr"].shape[0]
            n = batch["points"].shape[1]
            sel = select_pixels(
                batch["indptr"], batch["indices"], b, hw, n, cfg.loss.pixels_per_image, _step_generator(cfg.seed, di.rank, step)
            )
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                g, logit, f = net(batch["volume"], batch["points"], batch["volume_index"], batch["drr"])
            g, logit, f = g.float(), logit.float(), f.float()
            corr = correspondence_loss(g, f, sel, cfg.loss.tau, cfg.loss.variant)
            fg = foreground_bce(logit, batch["mask"])
            loss = corr + cfg.loss.fg_weight * fg
            if cfg.loss.oracle_weight > 0:
                g_sel = gather_pixel_features(g, sel.pixels)  # (B, P, d)
                loss = loss + cfg.loss.oracle_weight * oracle_feature_loss(g_sel, f, sel.positives, sel.valid)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss {loss.item()} at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            opt.step()
            sched.step()
            with torch.no_grad():
                acc = batch_accuracy(g.detach(), f.detach(), sel.pixels, sel.valid, batch["uv"], cfg.data.image_size)
            acc_sum += acc.item()
            loss_sum += loss.item()
            corr_sum += corr.item()
            fg_sum += fg.item()
            n_window += 1
            n_run += 1
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                dt = time.perf_counter() - t_window
                logged = {
                    "loss": loss_sum / n_window,
                    "corr_loss": corr_sum / n_window,
                    "fg_loss": fg_sum / n_window,
                    "acc": acc_sum / n_window,
                    "lr": float(sched.get_last_lr()[0]),
                    "samples_per_s": n_window * b * di.world / dt,
                    "data_share": t_data / dt,
                }
                logger.log("train", done, logged)
                if bar is not None:
                    bar.set_postfix(loss=f"{logged['loss']:.3f}", acc=f"{logged['acc']:.3f}", sps=f"{logged['samples_per_s']:.1f}")
                t_window, n_window, t_data = time.perf_counter(), 0, 0.0
                acc_sum = loss_sum = corr_sum = fg_sum = 0.0
            if val_loader is not None and ((cfg.eval_every and done % cfg.eval_every == 0) or done == cfg.steps):
                eval_metrics = evaluate(model, val_loader, device)
                logger.log("eval", done, eval_metrics)
                if bar is not None:
                    bar.write(
                        f"step {done}: held-out corr. accuracy {eval_metrics['val_acc']:.3f} "
                        f"(chance {eval_metrics['val_chance']:.3f}), fg IoU {eval_metrics['val_fg_iou']:.3f}"
                    )
            if done % cfg.ckpt_every == 0 or done == cfg.steps:
                if di.main:
                    last_path = str(_save_checkpoint(out, done, state(done, eval_metrics), cfg.keep_checkpoints))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        logger.close()
        del it
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    if di.world > 1:
        dist.barrier()
    run_time = time.perf_counter() - t_run
    model.encoder2d.to(memory_format=torch.contiguous_format)  # handed back as any loaded model is laid out
    return {
        "step": cfg.steps,
        "loss": logged.get("loss"),
        "acc": logged.get("acc"),
        "eval": eval_metrics,
        "checkpoint": last_path,
        "split": split,
        "samples_per_s": n_run * cfg.batch_size * di.world / max(run_time, 1e-9),
        "model": model,
        "rank": di.rank,
    }


# Model-config fields that do not change the shapes of the weights: the 3-D grid's geometry,
# and the bone (a femur model is a good start for a tibia model).
_WEIGHT_FREE = ("grid_size", "grid_spacing", "bone")
_REFINER = "encoder2d.refine"  # parameter-name prefix of the stacked 2-D refiner


def _init_weights(model: CorrespondenceModel, path: str) -> None:
    """Fine-tuning start: copy the weights of the model file (or checkpoint) at ``path``.

    The architecture must match; the 3-D grid's size and spacing and the bone may
    differ (the convolutions do not depend on them), which is how a coarse-grid model
    seeds a finer one and one bone's model another's. A model without a 2-D refiner
    may seed one with it (``model.refine2d``): the refiner keeps its fresh weights and,
    its output starting at zero, the model starts as the seed. A model with a refiner
    seeds one without it as the model it was stacked on (its refiner's weights dropped;
    the refiner stage freezes the rest), so a recipe whose init names a shipped file
    still runs after that file gains a refiner stage."""
    src = CorrespondenceModel.load(path)
    a, b = dataclasses.asdict(src.config), dataclasses.asdict(model.config)
    adds_refiner = a.get("refine2d", 0) == 0 and b["refine2d"] > 0
    drops_refiner = a.get("refine2d", 0) > 0 and b["refine2d"] == 0
    diff = {k: (a.get(k), v) for k, v in b.items()
            if a.get(k) != v and k not in _WEIGHT_FREE and not (k == "refine2d" and (adds_refiner or drops_refiner))}
    if diff:
        raise ValueError(f"init={path!r}: its architecture differs from the configured model (init, configured): {diff}")
    state = {k: v for k, v in src.state_dict().items() if not (drops_refiner and k.startswith(_REFINER))}
    missing, unexpected = model.load_state_dict(state, strict=not adds_refiner)
    if unexpected or any(not k.startswith(_REFINER) for k in missing):
        raise ValueError(f"init={path!r}: weights do not fit the configured model (missing {missing}, unexpected {unexpected})")


def export_model(checkpoint: str | os.PathLike[str], path: str | os.PathLike[str], **meta: Any) -> CorrespondenceModel:
    """Write the slim model file of a training checkpoint (weights + model config,
    no optimizer), recording the training config, data split, step and held-out
    metrics in its ``meta``; returns the model. ``CorrespondenceModel.load`` reads it."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if ck.get("format") != CKPT_FORMAT:
        raise ValueError(f"{checkpoint}: not a kneereg training checkpoint")
    model = CorrespondenceModel(ModelConfig(**ck["config"]["model"]))
    model.load_state_dict(ck["model"])
    model.save(path, train_config=ck["config"], split=ck["split"], step=ck["step"], metrics=ck.get("metrics", {}), **meta)
    return model


# ----------------------------------------------------------------------------- CLI


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``kneereg train`` on an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "train",
        help="train a correspondence model (one bone or the whole knee)",
        description="Train a model from a YAML config; key=value pairs override it "
        "(dotted keys for sections, e.g. model.feature_dim=32 data.patients=64). "
        "Run under `torchrun --nproc_per_node N -m kneereg train ...` for DDP.",
    )
    p.add_argument("--config", "-c", default=None, help="YAML config (e.g. configs/train-femur.yaml)")
    p.add_argument("--resume", action="store_true", help="continue from <out_dir>/last.pt")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    p.set_defaults(func=train_main)
    return p


def train_main(args: argparse.Namespace) -> int:
    """Entry point behind ``kneereg train``; prints the final held-out metrics as JSON."""
    overrides = list(args.overrides or [])
    if args.resume:
        overrides.append("resume=true")
    cfg = load_config(args.config, overrides)
    result = train(cfg)
    if result["rank"] == 0:
        summary = {k: v for k, v in result.items() if k not in ("model", "split")}
        print(json.dumps(summary, indent=1, default=str))
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":  # python -m kneereg.train --config ...
    parser = argparse.ArgumentParser(prog="python -m kneereg.train")
    sub = parser.add_subparsers(dest="cmd", required=True)
    add_train_parser(sub)
    ns = parser.parse_args(["train", *sys.argv[1:]])
    sys.exit(ns.func(ns))
