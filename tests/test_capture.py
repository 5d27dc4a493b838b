"""The capture-range study runs end to end on a tiny configuration and scores sensibly."""

from __future__ import annotations

from kneereg.capture import CaptureConfig, run_capture_study, write_capture_results
from kneereg.evaluate import registrar_global_solver


def test_tiny_capture_study(tmp_path) -> None:
    cfg = CaptureConfig(deltas=(2.0,), trials=2, trials_global=1, methods=("kneereg", "global"), conditions=("clean",), verbose=False)
    solver = registrar_global_solver(cfg.bone, cfg.patient_seed, cfg.spacing)
    result = run_capture_study(cfg, solver)
    methods = {r["method"] for r in result["rows"]}
    assert methods == {"kneereg", "global", "global, 2 views"}
    near = [r for r in result["rows"] if r["method"] == "kneereg"]
    # a 2 mm / 2 deg start on the clean DRR is well inside the refinement's capture range
    assert all(r["start_mtre"] < 5.0 for r in near)
    assert all(r["success"] and r["mtre"] < 0.5 for r in near), near
    summary = {(s["method"], s["delta"]): s for s in result["summary"]}
    assert summary[("kneereg", 2.0)]["n"] == 2 and summary[("kneereg", 2.0)]["sr"] == 1.0
    paths = write_capture_results(result, tmp_path)
    assert "global, 2 views" in paths["md"].read_text()


def test_flexed_knee_keeps_the_femur_and_moves_the_tibia() -> None:
    """``flexed_knee``: at the offset pose the flexed phantom's femur projects where the
    CT's does (up to voxelisation: the two grids sample it at other sub-voxel
    positions), without the offset it does not, and its tibia has turned."""
    import dataclasses

    import numpy as np

    import kneereg
    from kneereg.capture import flexed_knee
    from kneereg.io.ct import hu_to_mu
    from kneereg.phantom import make_knee
    from kneereg.phantom.params import KneeParams

    p = KneeParams.sample(3)
    knee = make_knee(p, spacing=2.0)
    vol, offset = flexed_knee(3, 15.0, 2.0, knee)
    flexed = make_knee(dataclasses.replace(p, flexion=p.flexion + 15.0), spacing=2.0)
    assert np.allclose(vol.data, hu_to_mu(flexed.hu)) and np.linalg.norm(offset) > 10.0
    proj = kneereg.Projector()
    T = kneereg.Pose.canonical_view(90.0, sod=700.0)
    T = kneereg.Pose(T.R, T.t - T.R @ np.asarray(knee.landmarks["medial_epicondyle"]))
    moved = kneereg.Pose(T.R, T.t - T.R @ offset)

    def drr(k, label, pose):
        return np.asarray(kneereg.render_drr(kneereg.Volume(np.where(k.labels == label, hu_to_mu(k.hu), 0), k.spacing, k.origin), pose, proj), dtype=np.float64)

    def rel(a, b):
        return float(np.abs(a - b).sum() / a.sum())

    femur = drr(knee, 1, T)
    assert rel(femur, drr(flexed, 1, moved)) < 0.1  # measured 0.06
    assert rel(femur, drr(flexed, 1, T)) > 0.5  # the offset is needed (measured 1.7)
    assert rel(drr(knee, 2, T), drr(flexed, 2, moved)) > 0.3  # the tibia turned 15 deg (measured 0.84)


def test_the_peers_run_the_same_protocol_on_the_same_starts() -> None:
    """DiffDRR and nanodrr are one mechanism (``capture.PEERS``): each runs on the starts
    the refinement gets, capped by ``peer_max_steps``; an unknown method is refused."""
    import pytest

    from kneereg.capture import METHODS, PEERS

    assert set(PEERS) == {"diffdrr", "nanodrr"} and set(PEERS) < set(METHODS)
    cfg = CaptureConfig(deltas=(2.0,), trials=1, trials_peers=1, deltas_peers=None, methods=("kneereg", "nanodrr", "diffdrr"),
                        conditions=("clean",), peer_max_steps=2, verbose=False)
    rows = run_capture_study(cfg)["rows"]
    assert {r["method"] for r in rows} == {"kneereg", "nanodrr", "diffdrr"}
    starts = {r["method"]: r["start_mtre"] for r in rows}
    assert starts["nanodrr"] == starts["diffdrr"] == starts["kneereg"] > 0.5
    assert all(1 <= r["steps"] <= 2 for r in rows if r["method"] in PEERS)
    with pytest.raises(ValueError, match="elastix"):
        run_capture_study(CaptureConfig(methods=("elastix",), verbose=False))
