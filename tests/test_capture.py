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
