"""Command start-up: ``kneereg --help`` and ``kneereg render`` of a 256^3 CT, end to end.

    python benchmarks/cli_start.py [--repeat 7]

Each command runs as a fresh process (``python -m kneereg ...``, the interpreter this
script runs under), so the times include interpreter start, imports, reading the CT and
writing the image. The peer of ``render`` is reading the same CT and nothing else
(``nibabel.load`` + ``numpy.asarray``, also a fresh process): the issue's bar is a render
that costs about as long as reading its CT. The CT is a procedural knee
(``kneereg.phantom.make_knee``, 1 mm) padded with air to 256^3, int16 HU, gzipped NIfTI.
Medians are printed and written to ``benchmarks/results/cli_start.md``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _ct_256(path: Path) -> None:
    import nibabel as nib

    from kneereg.phantom import make_knee

    hu = make_knee(5).hu
    out = np.full((256, 256, 256), -1000, np.int16)
    sl = tuple(slice(max((256 - n) // 2, 0), max((256 - n) // 2, 0) + min(n, 256)) for n in hu.shape)
    src = tuple(slice(max((n - 256) // 2, 0), max((n - 256) // 2, 0) + min(n, 256)) for n in hu.shape)
    out[sl] = np.clip(hu[src], -1024, 3071).astype(np.int16)
    nib.save(nib.Nifti1Image(out, np.eye(4)), str(path))


def _time(cmd: list[str], repeat: int) -> float:
    """Median wall time of ``cmd`` over ``repeat`` fresh processes (one warm-up first)."""
    subprocess.run(cmd, check=True, capture_output=True)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "cli_start.md"))
    a = ap.parse_args()
    py = sys.executable
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        ct = Path(tmp) / "ct256.nii.gz"
        _ct_256(ct)
        rows = {
            "python -c pass (interpreter)": _time([py, "-c", "pass"], a.repeat),
            "kneereg --help": _time([py, "-m", "kneereg", "--help"], a.repeat),
            "read the CT (nibabel + numpy)": _time([py, "-c", f"import nibabel, numpy; numpy.asarray(nibabel.load({str(ct)!r}).dataobj)"], a.repeat),
            "kneereg render CT --out drr.png": _time([py, "-m", "kneereg", "render", str(ct), "--out", str(Path(tmp) / "drr.png")], a.repeat),
        }
    lines = [
        "# Command start-up (fresh process each, median of %d)" % a.repeat,
        "",
        "`python benchmarks/cli_start.py`; 256^3 int16 CT (procedural knee padded with air, gzipped NIfTI); "
        f"{os.cpu_count()} logical CPUs, 1-min load average before / after: {load_before:.1f} / {os.getloadavg()[0]:.1f}"
        + (" (other processes shared the cores)." if max(load_before, os.getloadavg()[0]) > 1.0 else "."),
        "",
        "| command | median s |",
        "|---|---|",
        *(f"| {k} | {v:.3f} |" for k, v in rows.items()),
        "",
        f"render / read the CT: **{rows['kneereg render CT --out drr.png'] / rows['read the CT (nibabel + numpy)']:.2f}x**",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
