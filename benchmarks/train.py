"""Training throughput: samples/s of forward + backward + optimizer step.

At the default ``TrainConfig`` (= configs/train-femur.yaml: femur, 32^3 grid,
128 x 128 DRRs, batch 4 = 2 bones x 2 views, d = 16) this reports, on the CPU
(and on a GPU when one is present, ``--device cuda``):

* model samples/s (batches prepared beforehand: the model alone),
* data samples/s (the same batches produced by the DRR stream in-process),
* the share of an end-to-end step spent on data vs model when both run in one
  process (the training loop overlaps them with loader workers),
* peak memory (CPU max RSS; GPU max allocated).

Usage: ``python benchmarks/train.py [--steps 6] [--threads N] [--device cpu|cuda] [--config configs/X.yaml] [--loss both] [key=value ...]``

``--config``: a training recipe (its model, data, loss and ``freeze``; weights random,
its ``init`` is not loaded: only the step's cost is measured) instead of the defaults. ``--loss both``: the model step with kneereg's correspondence loss (the
all-points logsumexp chunked, the positives' from their own logits:
:func:`kneereg.losses.multi_positive_infonce`) and with the plain dense formulation
(``bmm`` of all (B, P, N) logits, masked ``logsumexp``); ``--memory-format both``: the
2-D encoder channels-last (as :mod:`kneereg.train` runs it) and contiguous. Arms are
separate copies of one model, interleaved step by step on the same batches (this
machine's speed drifts), with their ratios to the first (kneereg's) arm.

On a CPU shared with other jobs, ``--threads 1`` is often faster than 2: OpenMP
threads spin-wait on a core that another process holds.
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import time

import torch

from kneereg.data.dataset import DrrDataset, collate, prepare_patients, split_patients
from kneereg.losses import correspondence_loss, foreground_bce, gather_pixel_features, select_pixels
from kneereg.models.model import CorrespondenceModel
from kneereg.train import TrainConfig, _freeze, apply_overrides, from_dict, load_config


def dense_loss(pixel_map: torch.Tensor, point_feats: torch.Tensor, sel, tau: float) -> torch.Tensor:
    """Eq. (1) written plainly: every (B, P, N) logit held, the positives masked."""
    logits = torch.bmm(gather_pixel_features(pixel_map, sel.pixels), point_feats.transpose(1, 2)) / tau
    use = sel.valid & sel.positives.any(-1)
    keep = sel.positives | ~use[..., None]
    return (logits.logsumexp(-1) - logits.masked_fill(~keep, float("-inf")).logsumexp(-1))[use].mean()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--patients", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    ap.add_argument("--config", default=None, help="a training recipe (YAML) instead of the defaults")
    ap.add_argument("--loss", choices=["kneereg", "dense", "both"], default="kneereg")
    ap.add_argument("--memory-format", choices=["channels_last", "contiguous", "both"], default="channels_last",
                    help="the 2-D encoder's layout (kneereg.train: channels_last)")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.config:
        cfg = load_config(args.config, args.overrides)
    else:
        cfg = from_dict(TrainConfig, apply_overrides(TrainConfig().to_dict(), args.overrides))
    d, mc = cfg.data, cfg.model
    dev = torch.device(args.device)
    names = split_patients(d)["train"][: args.patients] if args.config else [str(d.first_seed + i) for i in range(args.patients)]
    dirs = prepare_patients(d, names, cfg.bone, mc.grid_size, mc.grid_spacing)
    ds = DrrDataset(dirs, d, cfg.batch_size, seed=0)
    t = time.perf_counter()
    batches = [collate(ds.batch_samples(b)) for b in range(args.steps + 1)]
    t_data = (time.perf_counter() - t) / len(batches)
    base = CorrespondenceModel(mc).to(dev)
    hw = d.image_size**2
    amp = dev.type == "cuda" and cfg.amp
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    losses = {"kneereg": correspondence_loss, "dense": dense_loss}
    # arms: (loss, 2-D memory format); the first is what kneereg.train runs
    arms = [(lo, mf) for lo in (["kneereg", "dense"] if args.loss == "both" else [args.loss])
            for mf in (["channels_last", "contiguous"] if args.memory_format == "both" else [args.memory_format])]
    models, opts = {}, {}
    for arm in arms:
        m = copy.deepcopy(base)
        if arm[1] == "channels_last":  # as kneereg.train runs it
            m.encoder2d.to(memory_format=torch.channels_last)
        _freeze(m, cfg.freeze)
        models[arm], opts[arm] = m, torch.optim.AdamW([q for q in m.parameters() if q.requires_grad], lr=1e-3)

    def step(batch: dict[str, torch.Tensor], i: int, arm: tuple[str, str]) -> None:
        model, opt = models[arm], opts[arm]
        batch = {k: v.to(dev) for k, v in batch.items()}
        drr = batch["drr"].contiguous(memory_format=torch.channels_last if arm[1] == "channels_last" else torch.contiguous_format)
        b, n = batch["drr"].shape[0], batch["points"].shape[1]
        sel = select_pixels(batch["indptr"], batch["indices"], b, hw, n, cfg.loss.pixels_per_image, torch.Generator().manual_seed(i))
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
            g, logit, f = model(batch["volume"], batch["points"], batch["volume_index"], drr)
        loss = losses[arm[0]](g.float(), f.float(), sel, cfg.loss.tau) + cfg.loss.fg_weight * foreground_bce(logit.float(), batch["mask"])
        opt.zero_grad()
        loss.backward()
        opt.step()

    for arm in arms:
        step(batches[0], 0, arm)  # warm-up
    spent = dict.fromkeys(arms, 0.0)
    for i, batch in enumerate(batches[1:], 1):
        for arm in arms if i % 2 else arms[::-1]:  # alternate which arm goes first
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            step(batch, i, arm)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            spent[arm] += time.perf_counter() - t
    t_model = spent[arms[0]] / args.steps
    bs = cfg.batch_size
    out = {
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu x {torch.get_num_threads()} threads",
        "batch_size": bs,
        "model_samples_per_s": round(bs / t_model, 2),
        "model_s_per_step": round(t_model, 3),
        "data_samples_per_s_in_process": round(bs / t_data, 1),
        "serial_step_share": {"data": round(t_data / (t_data + t_model), 3), "model": round(t_model / (t_data + t_model), 3)},
        "peak_cpu_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "params": sum(q.numel() for q in base.parameters()),
        "trained_params": sum(q.numel() for q in models[arms[0]].parameters() if q.requires_grad),
        "arms (loss, 2-D memory format): model samples/s": {f"{lo}, {mf}": round(bs * args.steps / spent[(lo, mf)], 2) for lo, mf in arms},
    }
    if len(arms) > 1:
        out["first arm vs each"] = {f"{lo}, {mf}": f"{spent[(lo, mf)] / spent[arms[0]]:.2f}x" for lo, mf in arms[1:]}
    if dev.type == "cuda":
        out["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
