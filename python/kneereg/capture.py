"""The capture-range study: how far from the truth may an iterative registration start?

Protocol (issue 7; DESIGN.md "Metrics"):

* **Cases.** One procedural knee (``kneereg.phantom.make_knee(patient_seed)``); the
  bone (femur by default) is registered. Per trial a true pose is drawn: an azimuth
  uniform in ``+-azimuth_deg`` about the long axis from the AP view, a tilt of up to
  ``tilt_deg`` about a random detector-parallel axis, the bone centroid on the
  optical axis at ``sod`` mm plus an in-plane shift of up to ``shift_mm``.
* **Starts.** The truth perturbed by ``Delta`` in {2, 5, 10, 20, 40, 80}: a rotation of
  ``Delta`` degrees about a uniformly random axis through the bone centroid, and a
  translation of ``Delta`` mm in a uniformly random direction (camera frame).
  The same truth and start are used for every method and condition of a trial.
* **Conditions.**
  ``clean``: the image is the DRR of the very bone volume the methods register.
  ``realistic``: a radiograph of the *whole* knee -- all four bones and soft tissue
  (``hu_to_mu`` of the full phantom CT) -- through :func:`realistic_radiograph`:
  photon counts ``N = photons * exp(-L)`` of the Siddon line integral ``L``, a
  Gaussian detector blur of ``blur_px`` pixels, Poisson noise, the log transform
  ``-log(N / photons)``, then a display mapping ``(L / max L) ** gamma`` -- a
  nonlinear, monotone intensity map no affine similarity undoes exactly. With
  ``flexion_deg`` the radiograph's knee is flexed that much more than the CT's (the
  same patient's phantom rebuilt at the new flexion, femur aligned): the tibia, fibula,
  patella and the leg's soft tissue no longer sit where the CT has them.
* **Bone volume** (what every method renders): the bone's attenuation in excess of
  water inside its label (:func:`kneereg.refine.bone_contrast`) -- its contrast against
  soft tissue. The same volume goes to kneereg and the peers.
* **Methods.** ``kneereg``: :func:`kneereg.refine.refine_pose` from the start.
  The intensity peers (:data:`PEERS`, those installed), one protocol (NCC + Adam, lr
  0.1 rad / 5 mm, stop at NCC > 0.999 or 250 steps, :mod:`kneereg.baselines.protocol`):
  ``diffdrr``, :func:`kneereg.baselines.diffdrr_registration.register_diffdrr` (Euler
  ZXY, rotation about the bone centroid); ``nanodrr``,
  :func:`kneereg.baselines.nanodrr_registration.register_nanodrr` (its ``Registration``
  module: ``so3_log`` about the volume's isocentre, 128 samples per ray). ``global``:
  a ``global_solver(images, projectors, view_poses, condition=...) -> Pose`` callable (the lead wires
  :class:`kneereg.register.Registrar`, whose refinement renders the bone volume above
  for ``clean`` and the bone over the CT's soft tissue for ``realistic``,
  ``refine_volume="tissue"``) followed by ``refine_pose``; it needs no start, so it is
  reported once per condition (Delta "-").
* **Metrics.** mTRE over ``n_points`` density-sampled bone points
  (:func:`kneereg.metrics.pose_errors`); success = mTRE < 5 mm. A kneereg result
  that fell back (``success=False``) is scored at the pose it returned -- the start --
  so fallbacks count as failures unless the start already was within 5 mm.
  Reported per method, condition and Delta: success rate, median mTRE, median time.

Run ``kneereg evaluate --capture-range`` (wired by the CLI) or
``python -m kneereg.capture --help``; writes ``results/capture_range.{md,png,json}``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from scipy import ndimage

from .drr import render_drr
from .geometry import Pose, Projector, rotation_matrix
from .io.ct import MU_WATER, hu_to_mu
from .labels import sample_points
from .metrics import SUCCESS_MM, pose_errors
from .refine import bone_contrast, refine_pose
from .similarity import SIMILARITIES
from .volume import Volume

__all__ = [
    "CaptureConfig",
    "METHODS",
    "PEERS",
    "add_capture_args",
    "capture_main",
    "perturb_pose",
    "realistic_radiograph",
    "run_capture_study",
    "summarize_capture",
]

GlobalSolver = Callable[..., Pose]
BONE_LABELS = {"femur": 1, "tibia": 2, "fibula": 3, "patella": 4}
PEERS = ("diffdrr", "nanodrr")
"""The intensity-registration peers the study runs where installed (the ``dev`` extra)."""
METHODS = ("kneereg", *PEERS, "global")


@dataclass
class CaptureConfig:
    """Settings of :func:`run_capture_study`.

    Defaults: kneereg ~2 min on 2 idle cores (6 trials x 6 Deltas x 2 conditions, ~1 s
    each); the peers dominate (1 trial each at 3 Deltas x 2 conditions, 20 s to several
    minutes each: 250 steps at ~0.2-4 s a step depending on load).
    """

    deltas: tuple[float, ...] = (2, 5, 10, 20, 40, 80)  # start offsets: deg and mm
    trials: int = 6  # kneereg trials per Delta and condition
    trials_peers: int = 1  # each peer's trials per Delta and condition (~20-90 s each)
    deltas_peers: tuple[float, ...] | None = (5, 20, 40)  # Deltas the peers run at (None: all)
    trials_global: int = 6  # global + refine trials per condition
    global_two_views: bool = True  # also global + refine from two views
    methods: tuple[str, ...] = METHODS  # those available run
    conditions: tuple[str, ...] = ("clean", "realistic")
    seed: int = 0  # poses, perturbations, noise
    patient_seed: int = 0  # make_knee seed
    spacing: float = 2.0  # phantom voxel size, mm
    bone: str = "femur"
    projector: Projector = field(default_factory=Projector)  # paper detector 128^2, 1.6 mm
    sod: float = 700.0  # source to bone centroid, mm
    azimuth_deg: float = 60.0  # true pose: azimuth range about the long axis
    tilt_deg: float = 10.0  # true pose: out-of-axis tilt
    shift_mm: float = 10.0  # true pose: in-plane shift
    photons: float = 2e4  # realistic: unattenuated photons per pixel
    blur_px: float = 1.0  # realistic: detector blur (Gaussian sigma, pixels)
    gamma: float = 0.6  # realistic: display mapping exponent
    flexion_deg: float = 0.0  # realistic: the radiograph's knee is flexed this much more than the CT's (the femur's pose is the truth)
    n_points: int = 2000  # mTRE points
    refine: dict[str, Any] = field(default_factory=dict)  # extra refine_pose kwargs
    peer_max_steps: int = 250
    peer_patience: int | None = None  # the peers' stall stop (not the protocol); None = off
    threads: int | None = None  # torch threads for the peers (None: leave as is)
    out_dir: str = "results"
    verbose: bool = True


def perturb_pose(truth: Pose, delta: float, centre: np.ndarray, rng: np.random.Generator) -> Pose:
    """``truth`` rotated by ``delta`` degrees about a random axis through the bone-frame
    point ``centre`` and translated by ``delta`` mm in a random direction (camera frame)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    Rd = rotation_matrix(axis * np.deg2rad(delta))
    c_cam = truth.R @ centre + truth.t
    R = Rd @ truth.R
    return Pose(R, c_cam + delta * direction - R @ centre)


def realistic_radiograph(
    knee: Volume,
    pose: Pose,
    projector: Projector,
    rng: np.random.Generator,
    photons: float = 2e4,
    blur_px: float = 1.0,
    gamma: float = 0.6,
) -> np.ndarray:
    """A degraded radiograph of the whole ``knee`` (attenuation, all tissues).

    ``N = photons * exp(-L)`` (Siddon line integral ``L``), Gaussian blur ``blur_px``,
    Poisson noise, ``L' = -log(N / photons)``, output ``(L' / max L') ** gamma`` in
    [0, 1]. Returns ``(H, W)`` float32.
    """
    return degrade(render_drr(knee, pose, projector), rng, photons, blur_px, gamma)


def degrade(line_integrals: np.ndarray, rng: np.random.Generator, photons: float = 2e4, blur_px: float = 1.0, gamma: float = 0.6) -> np.ndarray:
    """The detector of :func:`realistic_radiograph` applied to a rendered ``(H, W)``
    line-integral image: blurred counts, Poisson noise, log, normalised, display gamma."""
    L = np.asarray(line_integrals, dtype=np.float64)
    counts = ndimage.gaussian_filter(photons * np.exp(-L), blur_px) if blur_px > 0 else photons * np.exp(-L)
    counts = np.maximum(rng.poisson(counts), 1)
    Ln = -np.log(counts / photons)
    return (np.clip(Ln / max(float(Ln.max()), 1e-12), 0, 1) ** gamma).astype(np.float32)


def _truth(rng: np.random.Generator, centre: np.ndarray, cfg: CaptureConfig) -> Pose:
    base = Pose.canonical_view(rng.uniform(-cfg.azimuth_deg, cfg.azimuth_deg), 0.0)
    phi = rng.uniform(0, 2 * np.pi)
    tilt = rotation_matrix(np.array([np.cos(phi), np.sin(phi), 0.0]) * np.deg2rad(rng.uniform(0, cfg.tilt_deg)))
    R = tilt @ base.R
    shift = np.array([*rng.uniform(-cfg.shift_mm, cfg.shift_mm, 2), cfg.sod])
    return Pose(R, shift - R @ centre)


def _methods(cfg: CaptureConfig, global_solver: GlobalSolver | None) -> list[str]:
    out = []
    for m in cfg.methods:
        if m not in METHODS:
            raise ValueError(f"methods: unknown method {m!r}; expected one of {', '.join(METHODS)}")
        if m in PEERS:
            try:
                _peer(m)
            except ImportError as e:
                if cfg.verbose:
                    print(f"[capture] skipping {m}: {e}")
                continue
        if m == "global" and global_solver is None:
            continue
        out.append(m)
    return out


def _peer(name: str) -> Callable[..., Any]:
    """The peer's registration ``(image, volume, start, projector, centre, cfg) -> PeerResult``
    (ImportError where it is not installed)."""
    if name == "diffdrr":
        from .baselines.diffdrr_registration import register_diffdrr

        return lambda img, vol, start, proj, centre, cfg: register_diffdrr(img, vol, start, proj, max_steps=cfg.peer_max_steps, centre=centre, patience=cfg.peer_patience)
    from .baselines.nanodrr_registration import register_nanodrr

    return lambda img, vol, start, proj, centre, cfg: register_nanodrr(img, vol, start, proj, max_steps=cfg.peer_max_steps, patience=cfg.peer_patience)


def flexed_knee(patient_seed: int, flexion_deg: float, spacing: float, knee: Any = None) -> tuple[Volume, np.ndarray]:
    """The phantom of ``patient_seed`` rebuilt with its knee flexed ``flexion_deg`` more,
    as whole-CT attenuation, and the translation ``offset`` from the CT's frame to the
    flexed one's (the femur is fixed in both, up to voxelisation): a pose ``(R, t)`` of
    the CT's femur is ``(R, t - R @ offset)`` of the flexed volume. ``knee``: the
    unflexed phantom, if already built."""
    from dataclasses import replace

    from .phantom import make_knee
    from .phantom.params import KneeParams

    p = KneeParams.sample(patient_seed)
    knee = knee if knee is not None else make_knee(p, spacing=spacing)
    flexed = make_knee(replace(p, flexion=p.flexion + float(flexion_deg)), spacing=spacing)
    offset = np.asarray(flexed.landmarks["medial_epicondyle"], dtype=np.float64) - np.asarray(knee.landmarks["medial_epicondyle"], dtype=np.float64)
    return Volume(hu_to_mu(flexed.hu), flexed.spacing, flexed.origin), offset


def run_capture_study(cfg: CaptureConfig | None = None, global_solver: GlobalSolver | None = None) -> dict:
    """Run the study; returns ``{"config", "rows", "summary"}`` (see the module doc).

    ``rows``: one dict per (method, condition, Delta, trial) with ``mtre`` (mm), ``time``
    (s), ``success`` (mTRE < 5 mm), ``start_mtre`` and method details. ``summary``: one
    dict per (method, condition, Delta) with ``n``, ``sr``, ``median_mtre``,
    ``median_time``.
    """
    cfg = cfg or CaptureConfig()
    from .phantom import make_knee

    if cfg.bone not in BONE_LABELS:
        raise ValueError(f"bone: expected one of {sorted(BONE_LABELS)}, got {cfg.bone!r}")
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    methods = _methods(cfg, global_solver)
    knee = make_knee(cfg.patient_seed, spacing=cfg.spacing)
    mu = hu_to_mu(knee.hu)
    knee_vol, offset = Volume(mu, knee.spacing, knee.origin), np.zeros(3)
    if cfg.flexion_deg:
        knee_vol, offset = flexed_knee(cfg.patient_seed, cfg.flexion_deg, cfg.spacing, knee)
    bone_mu = Volume(np.where(knee.labels == BONE_LABELS[cfg.bone], mu, 0), knee.spacing, knee.origin)
    bone = bone_contrast(bone_mu, MU_WATER)
    points = sample_points(bone, cfg.n_points, seed=cfg.seed)
    assert isinstance(points, np.ndarray)  # no label map: points only
    centre = (bone.origin + np.argwhere(bone.data > 0) * bone.spacing).T @ bone.data[bone.data > 0] / bone.data.sum()
    proj = cfg.projector
    rng = np.random.default_rng(cfg.seed)
    rows: list[dict] = []

    def log(msg: str) -> None:
        if cfg.verbose:
            print(msg, flush=True)

    def record(method: str, cond: str, delta: float | None, trial: int, truth: Pose, start: Pose | None, pose: Pose, dt: float, **extra: Any) -> None:
        e = pose_errors(points, pose, truth)
        row = dict(method=method, condition=cond, delta=delta, trial=trial, mtre=e.mtre, depth=e.depth, in_plane=e.in_plane,
                   rotation_deg=e.rotation_deg, time=dt, success=bool(e.mtre < SUCCESS_MM),
                   start_mtre=None if start is None else pose_errors(points, start, truth).mtre, **extra)
        rows.append(row)
        log(f"[capture] {cond:9s} {method:8s} delta={delta!s:>4} trial={trial} mTRE={e.mtre:8.2f} mm  time={dt:6.2f} s")

    def images(truth: Pose, noise_rng: np.random.Generator) -> dict[str, np.ndarray]:
        out = {}
        if "clean" in cfg.conditions:
            out["clean"] = render_drr(bone, truth, proj)
        if "realistic" in cfg.conditions:
            out["realistic"] = realistic_radiograph(knee_vol, Pose(truth.R, truth.t - truth.R @ offset), proj, noise_rng, cfg.photons, cfg.blur_px, cfg.gamma)
        return out

    peers = {m: _peer(m) for m in methods if m in PEERS}
    n_max = max(cfg.trials, cfg.trials_peers if peers else 0)
    for delta in cfg.deltas:
        for trial in range(n_max):
            truth = _truth(rng, centre, cfg)
            start = perturb_pose(truth, float(delta), centre, rng)
            ims = images(truth, np.random.default_rng(rng.integers(2**63)))
            for cond, img in ims.items():
                if "kneereg" in methods and trial < cfg.trials:
                    t0 = time.perf_counter()
                    res = refine_pose(img, bone, start, proj, **cfg.refine)
                    record("kneereg", cond, delta, trial, truth, start, res.pose, time.perf_counter() - t0,
                           reported_success=res.success, reason=res.reason)
                if trial < cfg.trials_peers and (cfg.deltas_peers is None or delta in cfg.deltas_peers):
                    for name, register in peers.items():
                        t0 = time.perf_counter()
                        pres = register(img, bone, start, proj, centre, cfg)
                        record(name, cond, delta, trial, truth, start, pres.pose, time.perf_counter() - t0,
                               steps=pres.steps, converged=pres.converged)
    if "global" in methods:
        # one view, then (global_two_views) two calibrated views -- the second turned
        # 90 deg about the long axis through the bone centroid: the depth one view
        # cannot pin down
        assert global_solver is not None
        spin = rotation_matrix([0.0, 0.0, np.pi / 2])
        for nv in (1, 2) if cfg.global_two_views else (1,):
            method = "global" if nv == 1 else "global, 2 views"
            for trial in range(cfg.trials_global):
                truth = _truth(rng, centre, cfg)
                poses = [truth, Pose(truth.R @ spin, truth.t + truth.R @ centre - truth.R @ spin @ centre)][:nv]
                rel = [(p @ truth.inverse()).matrix for p in poses[1:]]
                noise = rng.integers(2**63)
                per_view = [images(p, np.random.default_rng(noise + j)) for j, p in enumerate(poses)]
                for cond in per_view[0]:
                    imgs, projs = [v[cond] for v in per_view], [proj] * nv
                    t0 = time.perf_counter()
                    g = global_solver(imgs, projs, rel, condition=cond)
                    if getattr(global_solver, "refines", False):  # the solver already refined (kneereg.Registrar)
                        record(method, cond, None, trial, truth, None, g, time.perf_counter() - t0)
                        continue
                    res = refine_pose(imgs, bone, g, projs, view_poses=[np.eye(4), *rel] if nv > 1 else None, **cfg.refine)
                    record(method, cond, None, trial, truth, None, res.pose, time.perf_counter() - t0,
                           reported_success=res.success, reason=res.reason, global_mtre=pose_errors(points, g, truth).mtre)
    cfg_dict = asdict(cfg)
    cfg_dict["projector"] = proj.to_dict()
    return {"config": cfg_dict, "rows": rows, "summary": summarize_capture(rows)}


def summarize_capture(rows: Sequence[dict]) -> list[dict]:
    """Per (method, condition, Delta): ``n``, ``sr``, ``median_mtre``, ``median_in_plane``,
    ``median_depth`` (mm: the error's detector-parallel and along-ray parts, see
    :func:`kneereg.metrics.pose_errors`), ``median_rotation_deg``, ``median_time``."""
    keys = sorted({(r["method"], r["condition"], r["delta"]) for r in rows}, key=lambda k: (k[1], k[0], -1 if k[2] is None else k[2]))
    out = []
    for m, c, d in keys:
        sel = [r for r in rows if (r["method"], r["condition"], r["delta"]) == (m, c, d)]
        med = {f"median_{k}": float(np.median([r[k] for r in sel])) for k in ("mtre", "in_plane", "depth", "rotation_deg", "time")}
        out.append(dict(method=m, condition=c, delta=d, n=len(sel), sr=float(np.mean([r["success"] for r in sel])), **med))
    return out


def _markdown(result: dict) -> str:
    cfg = result["config"]
    lines = [
        "# Capture range: kneereg refinement vs DiffDRR and nanodrr",
        "",
        f"Procedural knee seed {cfg['patient_seed']}, {cfg['bone']} at {cfg['spacing']} mm, detector "
        f"{cfg['projector']['shape'][0]}x{cfg['projector']['shape'][1]} px, {cfg['projector']['pixel_spacing'][0]} mm, "
        f"sdd {cfg['projector']['sdd']} mm, sod {cfg['sod']} mm. Start = truth rotated Delta deg about a random axis "
        f"and shifted Delta mm in a random direction. Success = mTRE < {SUCCESS_MM} mm. Times on the machine that ran "
        "it (wall clock, shared 2-core CPU). See `kneereg.capture` for the protocol.",
        "",
        "Medians over all trials; in-plane and depth are the error's detector-parallel and along-ray "
        "parts (`kneereg.metrics.pose_errors`): one view pins down depth worst.",
        "",
        "| condition | method | Delta | n | success rate | median mTRE (mm) | in-plane (mm) | depth (mm) | rotation (deg) | median time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in result["summary"]:
        d = "-" if s["delta"] is None else f"{s['delta']:g}"
        lines.append(f"| {s['condition']} | {s['method']} | {d} | {s['n']} | {100 * s['sr']:.0f}% | {s['median_mtre']:.2f} | "
                     f"{s['median_in_plane']:.2f} | {s['median_depth']:.2f} | {s['median_rotation_deg']:.2f} | {s['median_time']:.2f} |")
    return "\n".join(lines) + "\n"


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    conds = sorted({s["condition"] for s in result["summary"]}, key=["clean", "realistic"].index)
    fig, axes = plt.subplots(1, len(conds), figsize=(5.5 * len(conds), 4), squeeze=False, sharey=True)
    styles = {"kneereg": ("C0", "o"), "diffdrr": ("C1", "s"), "nanodrr": ("C4", "^"), "global": ("C2", "--"), "global, 2 views": ("C3", ":")}
    for ax, cond in zip(axes[0], conds):
        for m in styles:
            sel = [s for s in result["summary"] if s["method"] == m and s["condition"] == cond]
            if not sel:
                continue
            col, mk = styles[m]
            if m.startswith("global"):
                what = "two views" if "2" in m else "one view"
                ax.axhline(100 * sel[0]["sr"], color=col, ls=mk, lw=2, label=f"kneereg global + refine, {what} (no start, n={sel[0]['n']})")
                continue
            d = [s["delta"] for s in sel]
            ax.plot(d, [100 * s["sr"] for s in sel], marker=mk, color=col, label=f"{m} (n={'/'.join(sorted({str(s['n']) for s in sel}))})")
        ax.set_xscale("log")
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())  # only the Delta ticks
        ax.set_xticks(result["config"]["deltas"])
        ax.set_xticklabels([f"{x:g}" for x in result["config"]["deltas"]])
        ax.set_xlabel("start offset Delta (deg and mm)")
        ax.set_title(f"{cond} radiograph")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    axes[0][0].set_ylabel(f"success rate (%), mTRE < {SUCCESS_MM:g} mm")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_capture_results(result: dict, out_dir: str | Path = "results") -> dict[str, Path]:
    """Write ``capture_range.md``, ``capture_range.png`` and ``capture_range.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / "capture_range.md", "png": out / "capture_range.png", "json": out / "capture_range.json"}
    from .io.atomic import atomic_path

    for key, text in (("md", _markdown(result)), ("json", json.dumps(result, indent=1, default=str))):
        with atomic_path(paths[key]) as tmp:
            tmp.write_text(text)
    try:
        _plot(result, paths["png"])
    except ImportError:  # matplotlib is a dev extra
        del paths["png"]
    return paths


def add_capture_args(p: argparse.ArgumentParser) -> None:
    """The capture-study options (for ``kneereg evaluate --capture-range``)."""
    d = CaptureConfig()
    g = p.add_argument_group("capture range")
    g.add_argument("--deltas", type=float, nargs="+", default=list(d.deltas), help="start offsets, deg and mm (default %(default)s)")
    g.add_argument("--trials", type=int, default=d.trials, help="kneereg trials per Delta and condition (default %(default)s)")
    g.add_argument("--trials-peers", "--trials-diffdrr", type=int, default=d.trials_peers, help="each peer's (DiffDRR, nanodrr) trials per Delta and condition (default %(default)s)")
    g.add_argument("--deltas-peers", "--deltas-diffdrr", type=float, nargs="+", default=list(d.deltas_peers or d.deltas), help="Deltas the peers run at (default %(default)s)")
    g.add_argument("--trials-global", type=int, default=d.trials_global, help="global + refine trials per condition (default %(default)s)")
    g.add_argument("--methods", nargs="+", default=list(d.methods), choices=list(METHODS), help="methods to run")
    g.add_argument("--conditions", nargs="+", default=list(d.conditions), choices=["clean", "realistic"])
    g.add_argument("--seed", type=int, default=d.seed)
    g.add_argument("--patient-seed", type=int, default=d.patient_seed)
    g.add_argument("--spacing", type=float, default=d.spacing, help="phantom voxel size, mm (default %(default)s)")
    g.add_argument("--flexion-deg", type=float, default=d.flexion_deg, help="realistic radiographs of the knee flexed this much more than the CT's (default %(default)s)")
    g.add_argument("--bone", default=d.bone, choices=sorted(BONE_LABELS))
    g.add_argument("--peer-max-steps", "--diffdrr-max-steps", type=int, default=d.peer_max_steps)
    g.add_argument("--peer-patience", "--diffdrr-patience", type=int, default=d.peer_patience, help="stop a peer after this many steps without NCC gain (off by default: the protocol)")
    g.add_argument("--similarity", default="gradncc", choices=list(SIMILARITIES), help="similarity of the refinement-alone rows (the global rows use the registrar's, kneereg.register.REFINE_DEFAULTS)")
    g.add_argument("--threads", type=int, default=None, help="torch threads for the peers")
    g.add_argument("--out-dir", default=None, help=f"where the results go (default {d.out_dir}; `kneereg evaluate`: Table 1's too, over its config's out_dir)")
    g.add_argument("--quiet", action="store_true")


def config_from_args(a: argparse.Namespace) -> CaptureConfig:
    return CaptureConfig(
        deltas=tuple(a.deltas), trials=a.trials, trials_peers=a.trials_peers,
        deltas_peers=None if a.deltas_peers is None else tuple(a.deltas_peers), trials_global=a.trials_global,
        methods=tuple(a.methods), conditions=tuple(a.conditions), seed=a.seed, patient_seed=a.patient_seed,
        spacing=a.spacing, flexion_deg=a.flexion_deg, bone=a.bone, peer_max_steps=a.peer_max_steps, peer_patience=a.peer_patience,
        refine={"similarity": a.similarity}, threads=a.threads, out_dir=a.out_dir or CaptureConfig.out_dir, verbose=not a.quiet,
    )


def capture_main(args: argparse.Namespace, global_solver: GlobalSolver | None = None) -> int:
    """Run the study from parsed :func:`add_capture_args` options and write the results."""
    cfg = config_from_args(args)
    result = run_capture_study(cfg, global_solver)
    paths = write_capture_results(result, cfg.out_dir)
    print(_markdown(result))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m kneereg.capture", description="Capture-range study: kneereg refinement vs DiffDRR.")
    add_capture_args(p)
    return capture_main(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
