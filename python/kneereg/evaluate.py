"""The paper's evaluation protocol on the procedural cohort (Table 1 layout).

For each bone with a model, patients are drawn from two groups: *seen* (training
patients of the model's stored split) and *unseen* (phantom seeds outside every
training range: ``unseen_first_seed`` onwards). For each patient, held-out poses are
drawn with the training-pose sampler from a seed stream disjoint from training; a
bone-only Siddon DRR is rendered at each pose (and at the pose turned 90 deg about the
long axis for the second view), registered with no initial pose in one view and in two
views, and scored with :mod:`kneereg.metrics`.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from tqdm import tqdm

from .drr import render_drr
from .geometry import Pose, Projector, rotation_matrix, sample_training_pose
from .io.atomic import atomic_path
from .metrics import correspondence_accuracy, format_table, pose_errors, summarize

if TYPE_CHECKING:  # torch-heavy; imported when an evaluation runs, not at CLI start
    from .register import Registrar

__all__ = ["EvalConfig", "run_evaluation", "add_evaluate_parser", "add_demo_parser"]


@dataclass
class EvalConfig:
    """What to evaluate (YAML keys are these field names)."""

    bones: list[str] = field(default_factory=lambda: ["femur", "patella"])  # one model per bone
    models: dict[str, str] = field(default_factory=dict)  # bone -> checkpoint (default: shipped)
    unseen_patients: int = 4  # held-out phantoms per bone
    unseen_first_seed: int = 900_000  # phantom seeds never used by any training config
    seen_patients: int = 2  # training patients re-evaluated (0 to skip the "seen" rows)
    poses_per_patient: int = 5
    pose_seed: int = 12345  # held-out pose stream (training draws from its own seeds)
    views: list[int] = field(default_factory=lambda: [1, 2])
    refine: bool = True  # also report "+ refine" rows (intensity refinement, kneereg.refine)
    refine_views: list[int] = field(default_factory=lambda: [1, 2])  # view counts that get a "+ refine" row
    min_similarity: float | None = None  # Registrar verification threshold (None: off)
    second_view_deg: float = 90.0  # the second view: turned this far about the long axis
    phantom_spacing: float = 1.0
    n_points: int = 4096
    matching: str = "top1"
    threshold_px: float = 3.0
    sdd: float = 1000.0
    pixel_spacing: float = 1.6
    image_size: int = 128
    sod: float = 700.0
    identity_model: str = "auto"  # whole-knee model for the bone-identity row ("auto": the shipped one, if any; "": none)
    out_dir: str = "results"
    figures: bool = True
    progress: bool = True

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: list[str] | None = None) -> "EvalConfig":
        data = yaml.safe_load(Path(path).read_text()) or {}
        return cls.from_dict(data, overrides)

    @classmethod
    def from_dict(cls, data: dict, overrides: list[str] | None = None) -> "EvalConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        for item in overrides or []:
            if "=" not in item:
                raise ValueError(f"override {item!r}: expected key=value")
            k, v = item.split("=", 1)
            data[k] = yaml.safe_load(v)
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"evaluation config: unknown keys {sorted(unknown)}; expected some of {sorted(names)}")
        return cls(**data)


def _projector(cfg: EvalConfig) -> Projector:
    return Projector(cfg.sdd, (cfg.pixel_spacing, cfg.pixel_spacing), (cfg.image_size, cfg.image_size))


def _second_view(pose: Pose, degrees: float) -> Pose:
    """The pose turned ``degrees`` about the bone's long axis (bone frame z) in place."""
    R = pose.R @ rotation_matrix([0.0, 0.0, np.deg2rad(degrees)])
    return Pose(R, pose.t)


def _variants(cfg: EvalConfig) -> list[tuple[int, bool]]:
    """(number of views, refined) of every registration run per pose."""
    return [(nv, False) for nv in cfg.views] + ([(nv, True) for nv in cfg.refine_views if nv in cfg.views] if cfg.refine else [])


def _seen_seeds(reg: "Registrar", n: int) -> list[int]:
    """Procedural training seeds of the model: ``meta["seen_phantom_seeds"]`` (a model
    fine-tuned on cohorts records its initialisation's seeds there), else the phantom
    seeds of its split (cohort patient names are not seeds)."""
    meta = getattr(reg.model, "meta", {}) or {}
    seeds = meta.get("seen_phantom_seeds")
    if seeds is None:
        split = meta.get("split") or {}
        seeds = [s for s in (split.get("train") or []) if str(s).isdigit()]
    return [int(s) for s in seeds[:n]]


def _case_rows(cfg: EvalConfig, bone: str, reg: "Registrar", group: str, seeds: list[int], bar: Any) -> tuple[list[dict], list[dict]]:
    from .phantom import make_knee

    proj = _projector(cfg)
    rng = np.random.default_rng(cfg.pose_seed)
    rows, cases = [], []
    for seed in seeds:
        knee = make_knee(int(seed), spacing=cfg.phantom_spacing)
        ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, bone)
        vol = ct.bone.volume
        eval_pts = ct.points[:: max(1, len(ct.points) // 2000)]
        for _ in range(cfg.poses_per_patient):
            truth = sample_training_pose(rng, sod=cfg.sod)
            second = _second_view(truth, cfg.second_view_deg)
            images = render_drr(vol, [truth, second], proj)
            for nv, refined in _variants(cfg):
                t0 = time.perf_counter()
                if nv == 1:
                    out = reg.register([images[0]], [proj], ct, refine=refined)
                else:
                    out = reg.register([images[0], images[1]], [proj, proj], ct, view_poses=[(second @ truth.inverse()).matrix], refine=refined)
                elapsed = (time.perf_counter() - t0) * 1e3
                m0 = out.matches[0]
                acc = correspondence_accuracy(m0["uv"], m0["points"], truth, proj) if len(m0["uv"]) else 0.0
                row: dict = {"bone": bone, "group": group, "views": nv, "refine": refined, "patient": seed, "solved": out.pose is not None, "success": out.success, "reason": out.reason, "corr_acc": acc, "time_ms": elapsed, "n_matches": int(sum(len(m["uv"]) for m in out.matches))}
                if out.refinement:
                    row.update(sim_before=out.refinement["similarity_before"], sim_after=out.refinement["similarity_after"], refine_applied=out.refinement["applied"])
                if out.pose is not None:  # scored whether or not verification accepted it ("success" says that)
                    row.update(pose_errors(eval_pts, out.pose, truth).as_dict(), p_success=out.p_success)
                    row["depth_std_mm"] = float(out.std_translation_mm[2]) if out.std_translation_mm is not None else float("nan")
                else:
                    row.update({"mtre": float("inf"), "in_plane": float("nan"), "depth": float("nan"), "rotation_deg": float("nan"), "translation_mm": float("nan")})
                rows.append(row)
                if nv == 1 and not refined:
                    cases.append({"row": row, "image": images[0], "registration": out, "truth": truth, "volume": vol})
                bar.update(1)
    return rows, cases


def _identity_rows(cfg: EvalConfig, path: str, seeds: list[int]) -> list[dict]:
    """The paper's 2D-3D bone-identity consistency of a whole-knee model (kneereg.identity)
    on bone-only DRRs of the whole knee (every bone) at held-out poses, one row each."""
    from .identity import identity_consistency, match_every_pixel, point_labels, single_bone_truth
    from .phantom import make_knee
    from .register import Registrar

    reg = Registrar(path, n_points=cfg.n_points, verification=None, refine_volume="attenuation")
    if reg.bone_name != "knee":
        raise ValueError(f"identity_model {path!r}: a whole-knee model (bone 'knee') is expected, got one for {reg.bone_name!r}")
    proj = _projector(cfg)
    rng = np.random.default_rng(cfg.pose_seed)
    rows = []
    for seed in seeds:
        knee = make_knee(int(seed), spacing=cfg.phantom_spacing)
        ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "knee")
        labels = point_labels(ct)
        for _ in range(cfg.poses_per_patient):
            truth = sample_training_pose(rng, sod=cfg.sod)
            t0 = time.perf_counter()
            m = match_every_pixel(reg, render_drr(ct.bone.volume, truth, proj), proj, ct)
            lab, count = single_bone_truth(ct, truth, proj)
            rows.append({"bone": "knee", "group": "unseen", "patient": seed, "identity": identity_consistency(m, labels, lab, count),
                         "single_bone_pixels": int((count == 1).sum()), "time_ms": (time.perf_counter() - t0) * 1e3})
    return rows


def _figure(path: Path, cases: list[dict], proj: Projector, title: str) -> None:
    from .viz import embedding_rgb, save_case_figure, silhouette_overlay

    ok = sorted((c for c in cases if np.isfinite(c["row"]["mtre"])), key=lambda c: c["row"]["mtre"])
    if not ok:
        return
    picks = {"easy": ok[0], "typical": ok[len(ok) // 2], "hard": ok[-1]}
    rows = []
    for name, c in picks.items():
        reg = c["registration"]
        truth_mask = render_drr(c["volume"], c["truth"], proj) > 0
        est_mask = render_drr(c["volume"], reg.pose, proj) > 0 if reg.pose is not None else np.zeros_like(truth_mask)
        m = reg.matches[0]
        emb = embedding_rgb(m["pixel_features"], m["confidence"] > 0.5)
        rows.append({"image": c["image"], "embedding": emb, "overlay": silhouette_overlay(c["image"], est_mask, truth_mask), "label": f"{name}: mTRE {c['row']['mtre']:.1f} mm"})
    save_case_figure(path, rows, title)


COLUMNS = [
    ("mean_corr_acc", "corr. acc. (<3 px)", "{:.2f}"),
    ("median_mtre", "median mTRE (mm)", "{:.1f}"),
    ("median_in_plane_all", "in-plane (mm)", "{:.2f}"),
    ("median_depth_all", "depth (mm)", "{:.1f}"),
    ("sr", "SR (<5 mm)", "{:.0%}"),
    ("mean_rotation_deg", "rot. (deg)", "{:.2f}"),
    ("mean_translation_mm", "trans. (mm)", "{:.1f}"),
    ("median_time_ms", "time (ms)", "{:.0f}"),
]
# Reliability of the verification's verdict (kneereg.verify): share reported
# success=true, and the precision / recall of that verdict against mTRE < 5 mm.
RELIABILITY_COLUMNS = [
    ("reported", "success=true", "{:.0%}"),
    ("precision", "precision", "{:.0%}"),
    ("recall", "recall", "{:.0%}"),
]


def run_evaluation(cfg: EvalConfig) -> dict:
    """Run the protocol; write ``table1.md``, ``table1.csv``, ``cases.csv`` and figures
    to ``cfg.out_dir``; return ``{"table": markdown, "summaries": [...], "rows": [...]}``."""
    from .register import Registrar, default_model_path

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    proj = _projector(cfg)
    # The test images are bone-only attenuation DRRs, so refinement renders that volume.
    registrars = {
        b: Registrar(cfg.models.get(b) or default_model_path(b), n_points=cfg.n_points, matching=cfg.matching, threshold_px=cfg.threshold_px, refine_volume="attenuation", min_similarity=cfg.min_similarity)
        for b in cfg.bones
    }
    plan = []
    for b, reg in registrars.items():
        if cfg.seen_patients:
            seen = _seen_seeds(reg, cfg.seen_patients)
            if seen:
                plan.append((b, "seen", seen))
        plan.append((b, "unseen", list(range(cfg.unseen_first_seed, cfg.unseen_first_seed + cfg.unseen_patients))))
    total = sum(len(s) for _, _, s in plan) * cfg.poses_per_patient * len(_variants(cfg))
    rows: list[dict] = []
    summaries = []
    with tqdm(total=total, desc="registering", unit="reg", disable=not cfg.progress) as bar:
        for bone, group, seeds in plan:
            r, cases = _case_rows(cfg, bone, registrars[bone], group, seeds, bar)
            rows += r
            for nv, refined in _variants(cfg):
                sel = [x for x in r if x["views"] == nv and x["refine"] == refined]
                summaries.append((f"{bone}, {group}, {nv} view{'s' if nv > 1 else ''}{' + refine' if refined else ''}", summarize(sel)))
            if cfg.figures and group == "unseen":
                _figure(out / f"cases_{bone}.png", cases, proj, f"{bone}: held-out patients, single view")
    table = format_table(summaries, COLUMNS)
    table += "\n\nVerification (kneereg.verify; precision and recall of success=true against mTRE < 5 mm):\n\n" + format_table(summaries, RELIABILITY_COLUMNS)
    identity = _identity_model(cfg.identity_model)
    if identity is not None:
        unseen = list(range(cfg.unseen_first_seed, cfg.unseen_first_seed + cfg.unseen_patients))
        ident = _identity_rows(cfg, identity, unseen)
        rows += ident
        table += (f"\n\nBone identity of the whole-knee model ({Path(identity).name}; paper 4.4: the share of single-bone pixels whose nearest CT point "
                  f"lies on the pixel's bone, bone-only DRRs of every bone, {len(unseen)} held-out knees x {cfg.poses_per_patient} poses): "
                  f"**{np.mean([r['identity'] for r in ident]):.1%}** (median {np.median([r['identity'] for r in ident]):.1%})")
    with atomic_path(out / "table1.md") as tmp:
        tmp.write_text(table + "\n")
    with atomic_path(out / "table1.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        keys = sorted({k for _, s in summaries for k in s})
        w.writerow(["setting", *keys])
        for label, s in summaries:
            w.writerow([label, *[s.get(k, "") for k in keys]])
    with atomic_path(out / "cases.csv") as tmp, open(tmp, "w", newline="") as fh:
        keys = sorted({k for r in rows for k in r})
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    with atomic_path(out / "eval_config.json") as tmp:
        tmp.write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    return {"table": table, "summaries": summaries, "rows": rows}


def _identity_model(setting: str) -> str | None:
    """The whole-knee model file of ``identity_model`` (None: no identity row)."""
    if setting == "auto":
        from .register import default_model_path, shipped_models

        return str(default_model_path("knee")) if "knee" in shipped_models() else None
    return setting or None


def registrar_global_solver(
    bone: str,
    patient_seed: int,
    spacing: float,
    model: str | None = None,
    refine: bool = True,
    refine_options: dict | None = None,
    refine_volumes: dict[str, str] | None = None,
    psf_px: float = 0.0,
    **registrar_options: Any,
) -> Any:
    """A ``global_solver(image, projector, view_poses, condition) -> Pose`` for
    :mod:`kneereg.capture`: the shipped model's correspondence + PnP solve on the
    study's phantom, in its CT frame.

    With ``refine`` (default) the solver is the registrar's whole pipeline -- several
    global hypotheses, each refined, the most similar kept; against the bone's contrast
    volume for the ``"clean"`` condition and the bone over the CT's soft tissue
    (``refine_volume="tissue"``) for ``"realistic"`` radiographs -- and says so (``solve.refines = True``), so the study does not
    refine again. A failed solve returns the AP view at the default distance (a naive
    guess, scored like any other pose), so the study reports it as the failure it is.
    ``refine_volumes`` overrides the volume per condition; ``psf_px`` is the realistic
    radiographs' detector blur (:attr:`kneereg.capture.CaptureConfig.blur_px`), which
    that condition's refinement models (``refine_pose(psf_px=...)``: a calibrated
    detector property, like its pixel size); ``registrar_options`` go to
    :class:`~kneereg.register.Registrar`.
    """
    from .phantom import make_knee
    from .register import Registrar, default_model_path

    # the refinement renders what the image holds: the bone's contrast for the clean
    # (bone-only contrast) DRRs, the bone over the CT's soft tissue for radiographs
    from .models.model import CorrespondenceModel

    net = CorrespondenceModel.load(model or default_model_path(bone))  # loaded once, shared
    vols = {"clean": "contrast", "realistic": "tissue", **(refine_volumes or {})}
    regs = {
        cond: Registrar(net, refine=refine, refine_volume=vol, refine_options={**(refine_options or {}), **({"psf_px": psf_px} if cond == "realistic" and psf_px else {})}, **registrar_options)
        for cond, vol in vols.items()
    }
    knee = make_knee(patient_seed, spacing=spacing)
    # one embedding of the CT serves every registrar (same model and sampling); prepared
    # by a "tissue" one when there is one, so it carries the soft tissue
    preparer = next((r for r in regs.values() if r.schedule_options.refine_volume == "tissue"), next(iter(regs.values())))
    ct = preparer.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, bone)

    def solve(image: np.ndarray | list[np.ndarray], projector: Projector | list[Projector], view_poses: list[np.ndarray] | None = None, condition: str = "realistic") -> Pose:
        images = image if isinstance(image, list) else [image]
        projectors = projector if isinstance(projector, list) else [projector]
        if condition not in regs:
            raise ValueError(f"condition: expected one of {sorted(regs)}, got {condition!r}")
        out = regs[condition].register(images, projectors, ct, view_poses=view_poses)
        return out.pose_ct if out.success and out.pose_ct is not None else Pose.canonical_view(0.0, 700.0)

    solve.refines = refine  # type: ignore[attr-defined]
    return solve


def _evaluate_main(a: argparse.Namespace) -> int:
    if a.capture_range:
        from .capture import capture_main

        from .capture import config_from_args

        # the realistic radiographs' detector blur is known to their refinement (calibration)
        solver = registrar_global_solver(a.bone, a.patient_seed, a.spacing, psf_px=config_from_args(a).blur_px) if "global" in a.methods else None
        return capture_main(a, solver)
    overrides = [*(a.overrides or []), *([f"out_dir={a.out_dir}"] if a.out_dir else [])]  # the flag wins over the config
    cfg = EvalConfig.from_yaml(a.config, overrides) if a.config else EvalConfig.from_dict({}, overrides)
    return _run_and_print(cfg)


def _run_and_print(cfg: EvalConfig) -> int:
    res = run_evaluation(cfg)
    print(res["table"])
    print(f"\nwrote {cfg.out_dir}/: table1.md, table1.csv, cases.csv" + (", cases_<bone>.png" if cfg.figures else ""))
    return 0


def add_evaluate_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="the paper's evaluation protocol on held-out procedural patients")
    from .capture import add_capture_args

    p.add_argument("--config", help="YAML evaluation config (configs/eval-femur.yaml)")
    p.add_argument("overrides", nargs="*", help="key=value overrides of the config")
    p.add_argument("--capture-range", action="store_true", help="run the capture-range study (refinement vs DiffDRR and nanodrr vs global + refinement) instead")
    add_capture_args(p)
    p.set_defaults(func=_evaluate_main)


DEMO = {"unseen_patients": 3, "seen_patients": 1, "poses_per_patient": 4, "out_dir": "results/demo"}


def _demo_main(a: argparse.Namespace) -> int:
    cfg = EvalConfig.from_dict(dict(DEMO), a.overrides)
    print(f"kneereg demo: {cfg.unseen_patients} held-out procedural knees x {cfg.poses_per_patient} poses, bones {cfg.bones}, 1 and 2 views, shipped models")
    return _run_and_print(cfg)


def add_demo_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job: register held-out procedural knees with the shipped models")
    p.add_argument("overrides", nargs="*", help="key=value overrides (e.g. unseen_patients=8)")
    p.set_defaults(func=_demo_main)
