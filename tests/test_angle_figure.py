"""The joint-angle figure of a ``--bone all --csv`` session (``kneereg angles``): the CSV
read back exactly, each curve drawn where the closed-form axis mapping puts it, gaps
where a joint was not reported, and bad input named."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from kneereg.cli import main
from kneereg.knee import ANGLE_FIELDS, CSV_FIELDS, read_angles_csv
from kneereg.viz import ANGLE_COLOURS, joint_angle_figure

N = 10
FLEX = np.linspace(0.0, 90.0, N)


def _session(path: Path, missing_pf: int = 4) -> Path:
    """A session CSV: the tibiofemoral joint flexing 0 -> 90 deg at valgus 3 and
    external rotation -5; the patellofemoral joint at half the flexion, not reported
    (a bone not verified) in row ``missing_pf``."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_FIELDS))
        w.writeheader()
        for i in range(N):
            row = {k: "" for k in CSV_FIELDS}
            row.update({"radiographs": f"f{i}.png", "side": "left", "tibiofemoral_flexion_deg": FLEX[i],
                        "tibiofemoral_valgus_deg": 3.0, "tibiofemoral_external_rotation_deg": -5.0})
            if i != missing_pf:
                row.update({"patellofemoral_flexion_deg": FLEX[i] / 2, "patellofemoral_valgus_deg": 1.0,
                            "patellofemoral_external_rotation_deg": 2.0})
            w.writerow(row)
    return path


def _pixels(panel: np.ndarray, key: str) -> np.ndarray:
    """(row, col) of the curve pixels drawn in ``key``'s colour exactly, below the legend."""
    c = np.array([int(255 * x) for x in ANGLE_COLOURS[key]], np.uint8)
    hit = np.all(panel == c, axis=-1)
    hit[:30] = False
    return np.argwhere(hit)


def test_the_csv_reads_back_with_gaps(tmp_path: Path) -> None:
    a = read_angles_csv(_session(tmp_path / "s.csv"))
    assert list(a) == ["tibiofemoral", "patellofemoral"] and list(a["tibiofemoral"]) == list(ANGLE_FIELDS)
    np.testing.assert_allclose(a["tibiofemoral"]["flexion_deg"], FLEX)
    pf = a["patellofemoral"]["flexion_deg"]
    assert np.isnan(pf[4]) and np.isfinite(np.delete(pf, 4)).all()


def test_curves_lie_where_the_axes_put_them(tmp_path: Path) -> None:
    angles = read_angles_csv(_session(tmp_path / "s.csv"))
    h = 240
    img = joint_angle_figure(angles, width=720, panel_height=h)
    assert img.shape == (2 * h, 720, 3) and img.dtype == np.uint8
    tf, pf = img[:h], img[h:]
    # tibiofemoral values span -5..90 deg: padded to -10..95, rounded out to ticks of 20
    lo, hi, top, bottom = -20.0, 100.0, 34, h - 30
    y = lambda v: bottom - (bottom - top) * (v - lo) / (hi - lo)  # noqa: E731
    for key, v in (("valgus_deg", 3.0), ("external_rotation_deg", -5.0)):
        px = _pixels(tf, key)
        assert len(px) > 300 and abs(np.median(px[:, 0]) - y(v)) <= 1.0, (key, np.median(px[:, 0]), y(v))
    flex = _pixels(tf, "flexion_deg")
    cols = np.unique(flex[:, 1])
    mean_row = np.array([flex[flex[:, 1] == c, 0].mean() for c in cols])
    assert np.corrcoef(cols, mean_row)[0, 1] < -0.99  # rising flexion: the curve climbs
    assert abs(mean_row[0] - y(0.0)) <= 2.0 and abs(mean_row[-1] - y(90.0)) <= 2.0
    # a truth series: thin grey, where the same axes put it, beneath the curves
    shown = joint_angle_figure(angles, width=720, panel_height=h, truth={"tibiofemoral": {"valgus_deg": np.full(N, 13.0)}})[:h]
    grey = np.argwhere(np.all(shown == 150, axis=-1))
    assert len(grey) > 300 and abs(np.median(grey[:, 0]) - y(13.0)) <= 1.0
    assert len(_pixels(shown, "valgus_deg")) == len(_pixels(tf, "valgus_deg"))
    # patellofemoral: no curve between frames 3 and 5 (frame 4 not reported)
    x = lambda i: 56 + (720 - 16 - 56) * i / (N - 1)  # noqa: E731
    pf_cols = _pixels(pf, "flexion_deg")[:, 1]
    assert not np.any((pf_cols > x(3) + 3) & (pf_cols < x(5) - 3))
    assert np.any(pf_cols < x(3)) and np.any(pf_cols > x(5))


def test_the_command_writes_the_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "fig" / "angles.png"
    assert main(["angles", str(_session(tmp_path / "s.csv")), "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (480, 720, 3)
    assert "tibiofemoral, patellofemoral over 10 frame(s)" in capsys.readouterr().out
    assert list(out.parent.iterdir()) == [out]  # no temporary left


def test_bad_input_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "poses.csv"
    other.write_text("frame,mode\n0,tracked\n")
    assert main(["angles", str(other), "--out", str(tmp_path / "a.png")]) == 2
    err = capsys.readouterr().err
    assert "joint-angle columns" in err and "tibiofemoral_flexion_deg" in err and "frame" in err
    assert main(["angles", str(_session(tmp_path / "s.csv")), "--out", str(tmp_path / "a.jpg")]) == 2
    assert "expected a .png path" in capsys.readouterr().err
    assert main(["angles", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "a.png")]) == 2
    assert not (tmp_path / "a.png").exists()
    with pytest.raises(ValueError, match="at least one joint"):
        joint_angle_figure({})
