"""Train a tiny femur model on a few procedural patients in about a minute (2 CPU cores).

    python examples/train_tiny.py [out_dir]

Four phantom knees at 2 mm (three for training, one held out), 64 x 64 DRRs with
3.2 mm pixels, a 24^3 grid of 6 mm and narrow U-Nets. Prints the held-out
correspondence accuracy (share of bone pixels whose best-matching point projects
within 3 px) next to its chance level. The same API trains the shipped models:
see configs/train-femur.yaml.
"""

from __future__ import annotations

import sys

from kneereg.train import TrainConfig, train
from kneereg.data.dataset import DataConfig
from kneereg.models.model import ModelConfig


def main() -> None:
    out = sys.argv[1] if len(sys.argv) > 1 else "runs/tiny-femur"
    cfg = TrainConfig(
        bone="femur",
        out_dir=out,
        steps=150,
        batch_size=4,
        log_every=10,
        eval_every=0,  # evaluate once, at the end
        eval_views=8,
        ckpt_every=150,
        resume=True,  # re-running continues (or just re-evaluates) the same run
        threads=2,
        model=ModelConfig(feature_dim=16, width3d=4, depth3d=2, width2d=8, depth2d=3, grid_size=24, grid_spacing=6.0),
        data=DataConfig(
            patients=4,
            val_patients=1,
            phantom_spacing=2.0,
            soft_tissue=False,
            n_points=1024,
            pool_size=20_000,
            image_size=64,
            pixel_spacing=3.2,
            views_per_volume=2,
            num_workers=0,
        ),
    )
    cfg.data.augment.enabled = False
    cfg.optim.lr = 1e-2
    cfg.optim.warmup_steps = 10
    cfg.loss.pixels_per_image = 256
    result = train(cfg)
    m = result["eval"]
    print(
        f"held-out correspondence accuracy (< 3 px): {m['val_acc']:.3f} "
        f"(chance {m['val_chance']:.3f}) on {int(m['val_pixels'])} bone pixels; "
        f"{result['samples_per_s']:.1f} training samples/s; checkpoint {result['checkpoint']}"
    )


if __name__ == "__main__":
    main()
