"""Training throughput: samples/s of forward + backward + optimizer step.

At the default ``TrainConfig`` (= configs/train-femur.yaml: femur, 32^3 grid,
128 x 128 DRRs, batch 4 = 2 bones x 2 views, d = 16) this reports, on the CPU
(and on a GPU when one is present, ``--device cuda``):

* model samples/s (batches prepared beforehand: the model alone),
* data samples/s (the same batches produced by the DRR stream in-process),
* the share of an end-to-end step spent on data vs model when both run in one
  process (the training loop overlaps them with loader workers),
* peak memory (CPU max RSS; GPU max allocated).

Usage: ``python benchmarks/train.py [--steps 6] [--threads N] [--device cpu|cuda] [key=value ...]``

On a CPU shared with other jobs, ``--threads 1`` is often faster than 2: OpenMP
threads spin-wait on a core that another process holds.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from kneereg.data.dataset import DrrDataset, collate, prepare_patients
from kneereg.losses import correspondence_loss, foreground_bce, select_pixels
from kneereg.models.model import CorrespondenceModel
from kneereg.train import TrainConfig, apply_overrides, from_dict


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--patients", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    cfg = from_dict(TrainConfig, apply_overrides(TrainConfig().to_dict(), args.overrides))
    d, mc = cfg.data, cfg.model
    dev = torch.device(args.device)
    dirs = prepare_patients(d, [str(d.first_seed + i) for i in range(args.patients)], cfg.bone, mc.grid_size, mc.grid_spacing)
    ds = DrrDataset(dirs, d, cfg.batch_size, seed=0)
    t = time.perf_counter()
    batches = [collate(ds.batch_samples(b)) for b in range(args.steps + 1)]
    t_data = (time.perf_counter() - t) / len(batches)
    model = CorrespondenceModel(mc).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    hw = d.image_size**2
    amp = dev.type == "cuda" and cfg.amp
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def step(batch: dict[str, torch.Tensor], i: int) -> None:
        batch = {k: v.to(dev) for k, v in batch.items()}
        b, n = batch["drr"].shape[0], batch["points"].shape[1]
        sel = select_pixels(batch["indptr"], batch["indices"], b, hw, n, cfg.loss.pixels_per_image, torch.Generator().manual_seed(i))
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
            g, logit, f = model(batch["volume"], batch["points"], batch["volume_index"], batch["drr"])
        loss = correspondence_loss(g.float(), f.float(), sel, cfg.loss.tau) + cfg.loss.fg_weight * foreground_bce(logit.float(), batch["mask"])
        opt.zero_grad()
        loss.backward()
        opt.step()

    step(batches[0], 0)  # warm-up
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for i, batch in enumerate(batches[1:], 1):
        step(batch, i)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t_model = (time.perf_counter() - t) / args.steps
    bs = cfg.batch_size
    out = {
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu x {torch.get_num_threads()} threads",
        "batch_size": bs,
        "model_samples_per_s": round(bs / t_model, 2),
        "model_s_per_step": round(t_model, 3),
        "data_samples_per_s_in_process": round(bs / t_data, 1),
        "serial_step_share": {"data": round(t_data / (t_data + t_model), 3), "model": round(t_model / (t_data + t_model), 3)},
        "peak_cpu_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "params": sum(p.numel() for p in model.parameters()),
    }
    if dev.type == "cuda":
        out["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
