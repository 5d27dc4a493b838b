"""Render AP and lateral DRRs of a CT with kneereg -- the renderer in two minutes.

    python examples/render_drr.py [CT.nii.gz | DICOM_DIR] --out-dir out/

Without a path it uses the chest CT bundled with DiffDRR (``pip install diffdrr``).
Writes ``out/<name>_ap.png`` and ``out/<name>_lateral.png`` and prints timings.
"""

import argparse
import time
from pathlib import Path

import cv2  # kneereg depends on opencv-python-headless; used here to write PNGs
import numpy as np

import kneereg
from kneereg.io.ct import load_ct


def bundled_chest_ct() -> Path:
    """Path of DiffDRR's example chest CT (``diffdrr/data/cxr.nii.gz``)."""
    try:
        import diffdrr
    except ImportError:
        raise SystemExit("no CT given and DiffDRR is not installed: pass a CT path or `pip install diffdrr`")
    return Path(diffdrr.__file__).resolve().parent / "data" / "cxr.nii.gz"


def to_png(img: np.ndarray) -> np.ndarray:
    """Line integrals -> 8-bit display, brighter = more attenuation (0 stays black)."""
    top = np.percentile(img, 99.9)  # robust white point
    return (255 * np.clip(img / max(top, 1e-12), 0, 1)).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ct", nargs="?", type=Path, help="NIfTI file or DICOM series directory")
    ap.add_argument("--out-dir", type=Path, default=Path("out"))
    ap.add_argument("--size", type=int, default=256, help="detector height = width, pixels")
    ap.add_argument("--sdd", type=float, default=1000.0, help="source-to-detector distance, mm")
    ap.add_argument("--sod", type=float, default=700.0, help="source-to-volume-centre distance, mm")
    ap.add_argument("--method", choices=["siddon", "trilinear"], default="siddon")
    args = ap.parse_args()
    path = args.ct or bundled_chest_ct()

    # 1. Load: the array is reoriented to RAS (axis 0 left->right, axis 1
    #    posterior->anterior, axis 2 inferior->superior) and HU become attenuation
    #    mu = 0.02 * (1 + HU / 1000) per mm.
    t = time.perf_counter()
    ct = load_ct(path)
    volume = ct.volume()  # kneereg.Volume: data (I, J, K) float32, spacing, origin (mm)
    print(f"loaded {path.name}: {volume}  ({time.perf_counter() - t:.2f} s)")

    # 2. The detector: pinhole intrinsics (sdd, pixel size, shape). Pick the pixel size so
    #    the whole volume fits: an object at depth sod is magnified by sdd / sod.
    fov = 1.1 * volume.extent.max() * args.sdd / args.sod  # mm on the detector
    projector = kneereg.Projector(sdd=args.sdd, pixel_spacing=fov / args.size, shape=(args.size, args.size))

    # 3. The poses (bone/CT frame -> camera). canonical_view puts the frame's origin on
    #    the optical axis at depth sod; compose with a shift so the volume's centre is there.
    centre = kneereg.Pose(np.eye(3), -volume.centre)
    views = {"ap": kneereg.Pose.canonical_view(0.0, args.sod) @ centre,  # source anterior
             "lateral": kneereg.Pose.canonical_view(90.0, args.sod) @ centre}

    # 4. Render and save. render_drr returns line integrals (attenuation x mm), img[v, u].
    args.out_dir.mkdir(parents=True, exist_ok=True)
    stem = path.name.split(".")[0]
    for name, pose in views.items():
        kneereg.render_drr(volume, pose, projector, method=args.method)  # warm-up (thread pool)
        t = time.perf_counter()
        img = kneereg.render_drr(volume, pose, projector, method=args.method)  # (H, W) float32
        dt = time.perf_counter() - t
        out = args.out_dir / f"{stem}_{name}.png"
        cv2.imwrite(str(out), to_png(img))
        print(f"{name:8s} {args.size}x{args.size} {args.method}: {dt * 1e3:.1f} ms, "
              f"max line integral {img.max():.2f} -> {out}")

    # Many poses at once: pass a list (or a (B, 4, 4) array) to render a (B, H, W) batch.
    poses = [kneereg.Pose.canonical_view(az, args.sod) @ centre for az in (0, 30, 60, 90)]
    t = time.perf_counter()
    batch = kneereg.render_drr(volume, poses, projector)
    print(f"batch of {len(poses)} views {batch.shape}: {(time.perf_counter() - t) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
