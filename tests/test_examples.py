"""Every example runs end to end (small arguments; they print their results)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "script, args, expect",
    [
        ("examples/register_single_view.py", ["--out-dir", "{tmp}"], "success="),
        ("examples/register_single_view.py", ["--radiograph", "--refine", "--out-dir", "{tmp}"], "refinement:"),
        ("examples/register_two_views.py", [], "two views"),
        ("examples/evaluate.py", ["--patients", "1", "--poses", "1"], "median mTRE"),
        ("examples/diagnose_global.py", ["--patients", "1", "--poses", "1"], "2 views: median mTRE"),
        ("examples/evaluate_llp26.py", ["--subjects", "4", "--poses", "1"], "radiograph 1 view(s): median mTRE"),
        ("examples/embedding_bound.py", ["--models", str(ROOT / "python/kneereg/assets/models/patella.pt"), "--knees", "1", "--views", "1"], "oracle  <3px"),
    ],
)
def test_example_runs(script, args, expect, tmp_path):
    if "llp26" in script or "bound" in script:
        pytest.importorskip("musculoskeletal.models")  # the LLP26 shape model (the llp26 extra)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, str(ROOT / script), *[a.format(tmp=tmp_path) for a in args]],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert expect in out.stdout, out.stdout[-2000:]
