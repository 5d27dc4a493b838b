"""Fitting and checking the verification model (:mod:`kneereg.verify`).

Rows are plain dicts, one per registration, as ``examples/calibrate_verification.py``
collects them: the setting (``global-1``, ``refined-2``, ...), the verification
features, the truth errors (``mtre``; centroid translation error ``err_x``, ``err_y``
(in-plane) and ``err_z`` (depth), camera frame, mm; ``err_rot`` deg) and the raw
standard deviations (``sd_x``, ``sd_y``, ``sd_z``, ``sd_rot`` = the norm of the three
rotation SDs). :func:`fit_calibration` fits the logistic model and the interval
scales on calibration rows; :func:`reliability` measures precision, recall and
interval coverage on other rows.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.optimize import minimize

from .metrics import SUCCESS_MM
from .verify import FEATURES, Calibration, _lookup, side_refused, standardised, std_groups

Z95 = 1.959964
Z68 = 0.994458
COMPONENTS = ("x", "y", "z", "rot")
MIN_SD = 0.05  # mm / deg: no interval claims finer (rendering and interpolation noise; docs/verification.md)


def read_rows(paths: str | Path | Sequence[str | Path]) -> list[dict[str, Any]]:
    """The rows of one collected CSV, or of several (e.g. the shards of one collection) in
    turn, with ``has_pose`` as a bool (the CSV holds it as text)."""
    rows: list[dict[str, Any]] = []
    for p in [paths] if isinstance(paths, (str, Path)) else paths:
        with open(p, newline="") as fh:
            rows += [dict(r) for r in csv.DictReader(fh)]
    for r in rows:
        r["has_pose"] = str(r["has_pose"]).strip().lower() in ("1", "1.0", "true")
    return rows


def _matrix(rows: Sequence[dict[str, Any]], features: Sequence[str] = FEATURES) -> np.ndarray:
    return np.array([[float(r[f]) for f in features] for r in rows], dtype=np.float64)


def _usable(rows: Sequence[dict[str, Any]], features: Sequence[str] = FEATURES) -> list[dict[str, Any]]:
    """Rows with a pose and features (a registration refused before verification has none)."""
    return [r for r in rows if r.get("has_pose") and all(np.isfinite(float(r[f])) for f in features)]


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """L2-regularised logistic regression on standardised features: (mean, scale, coef, intercept)."""
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    z = standardised(x, mean, scale)

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        s = z @ w[:-1] + w[-1]
        p = 1.0 / (1.0 + np.exp(-s))
        nll = np.sum(np.logaddexp(0.0, s) - y * s) + 0.5 * l2 * np.sum(w[:-1] ** 2)
        g = np.concatenate([z.T @ (p - y) + l2 * w[:-1], [np.sum(p - y)]])
        return float(nll), g

    res = minimize(loss, np.zeros(z.shape[1] + 1), jac=True, method="L-BFGS-B")
    return mean, scale, res.x[:-1], float(res.x[-1])


def _threshold_for_precision(p: np.ndarray, y: np.ndarray, precision: float, floor: float = 0.5) -> float:
    """The lowest threshold >= ``floor`` whose accepted rows reach ``precision``."""
    for t in np.unique(np.concatenate([[floor], p[p >= floor]])):
        acc = p >= t
        if acc.sum() == 0 or y[acc].mean() >= precision:
            return float(t)
    return 1.0


def _groups(row: dict[str, Any]) -> tuple[str, str]:
    return std_groups(row["setting"], float(row.get("bone_only") or 0.0) > 0.5)


def _std_tables(rows: Sequence[dict[str, Any]], accepted: np.ndarray) -> tuple[dict[str, list[float]], dict[str, list[float]], dict[str, list[float]]]:
    """Per setting, and per setting and image kind (:func:`kneereg.verify.std_groups`):
    factors on the raw SDs, SDs for poses without raw ones, and floors added to the
    scaled SDs in quadrature (:func:`_sd_model`, at least :data:`MIN_SD`), such that
    +-1.96 SD covers 95% of the errors of the accepted calibration poses within 5 mm --
    of each calibration knee's errors under the model fitted without that knee, where the
    rows name >= 3 knees. The few wrong poses a threshold lets through are left out: an
    interval is for a registration that is right (whether it is, is ``p_success``'s
    job), and a single outlier would set a setting's floor (docs/verification.md)."""
    scale: dict[str, list[float]] = {}
    default: dict[str, list[float]] = {}
    floor: dict[str, list[float]] = {}
    for group in sorted({g for r in rows for g in _groups(r)}):
        mine = [group in _groups(r) for r in rows]
        right = [mine[i] and float(r["mtre"]) < SUCCESS_MM for i, r in enumerate(rows)]
        idx = [i for i in range(len(rows)) if right[i] and accepted[i]]
        if len(idx) < 4:  # too few accepted poses: fall back to every pose of the group within 5 mm
            idx = [i for i in range(len(rows)) if right[i]]
        if len(idx) < 2:
            continue
        err = np.array([[abs(float(rows[i][f"err_{c}"])) for c in COMPONENTS] for i in idx])
        sd = np.array([[float(rows[i][f"sd_{c}"]) for c in COMPONENTS] for i in idx])
        knees = np.array([str(rows[i].get("knee", i)) for i in idx])
        default[group] = [max(_covering(err[:, k]) / Z95, MIN_SD) for k in range(4)]
        ok = np.all(np.isfinite(sd) & (sd > 0), axis=1)
        if ok.sum() >= 2:
            fits = [_sd_model(err[ok, k], sd[ok, k], knees[ok], MIN_SD) for k in range(4)]
            scale[group] = [k for k, _ in fits]
            floor[group] = [max(f, MIN_SD) for _, f in fits]
    return scale, default, floor


def _covering(z: np.ndarray, level: float = 0.95) -> float:
    """The split-conformal quantile of ``|z|``: the ceil((n + 1) level)-th smallest value
    (the largest when n is too small), which a new draw from the same population stays
    below with probability >= ``level`` -- the plain empirical quantile undershoots that
    for the few dozen accepted poses a setting has."""
    z = np.sort(np.abs(np.asarray(z, float)))
    return float(z[min(int(math.ceil((len(z) + 1) * level)), len(z)) - 1])


def _sd_model(err: np.ndarray, sd: np.ndarray, knees: np.ndarray | None = None, min_floor: float = 0.0) -> tuple[float, float]:
    """``(k, f)`` of ``err ~ N(0, (k sd)^2 + f^2)``: the maximum-likelihood fit, both
    then scaled so that +-1.96 of the modelled SD covers 95% of ``err``. The floor ``f``
    is the error no raw SD foresees (rendering, noise), which a factor alone would
    stretch over the raw SDs' range. With ``knees`` (one id per row, >= 3 distinct) the
    95% is of out-of-fold z-scores, each knee's rows scored by the fit without that knee:
    intervals are for knees the calibration has not seen, and in-sample they came out
    too narrow on new knees (docs/verification.md). ``min_floor``: the least floor the
    intervals will report, applied before the z-scores (a fit whose floor collapsed to 0
    on errors of ~0 would score a new knee's 0.1 mm as thousands of SDs)."""
    err, sd = np.abs(np.asarray(err, float)), np.asarray(sd, float)
    k, f = _sd_ml(err, sd, min_floor)
    z = err / np.hypot(k * sd, f)
    if knees is not None and len(set(knees)) >= 3:
        knees = np.asarray(knees)
        for kid in set(knees):
            out = knees == kid
            if (~out).sum() >= 2:
                ko, fo = _sd_ml(err[~out], sd[~out], min_floor)
                z[out] = err[out] / np.hypot(ko * sd[out], fo)
    c = _covering(z) / Z95
    return max(float(k * c), 1e-4), max(float(f * c), 1e-4)


def _sd_ml(err: np.ndarray, sd: np.ndarray, min_floor: float = 0.0) -> tuple[float, float]:
    """The maximum-likelihood ``(k, f)`` of ``err ~ N(0, (k sd)^2 + f^2)``, ``f`` raised to ``min_floor``."""
    lo, hi = np.log(1e-4), np.log(1e3)

    def nll(p: np.ndarray) -> float:
        k, f = np.exp(np.clip(p, lo, hi))
        v = (k * sd) ** 2 + f**2
        return float(0.5 * np.sum(np.log(v) + err**2 / v))

    x0 = np.log(np.clip([np.quantile(err / sd, 0.68), np.quantile(err, 0.68) / 2], 1e-3, 1e2))
    k, f = np.exp(np.clip(minimize(nll, x0, method="Nelder-Mead").x, lo, hi))
    return float(k), max(float(f), min_floor)


REFINED = ("refined-1", "refined-2")


def fit_calibration(rows: Sequence[dict[str, Any]], precision: float = 0.99, l2: float = 1.0, meta: dict[str, Any] | None = None,
                    fit_on: Sequence[str] | None = None, features: Sequence[str] = FEATURES) -> Calibration:
    """Fit the verification model on calibration rows (module docstring).

    ``precision``: the default threshold is the lowest p (>= 0.5) at which the
    calibration rows it accepts are this share right. ``fit_on``: the settings whose
    rows the logistic model is fitted on (all when None); the calibration then scores
    only those (``meta["fitted_on"]``). The interval tables use every row either way.
    ``features``: other row keys than :data:`~kneereg.verify.FEATURES`, for experiments
    (``meta["features"]``; such a calibration scores matrices of them and cannot be saved).
    """
    use = _usable(rows, features)
    if fit_on is not None and not set(fit_on) & {r["setting"] for r in use}:
        raise ValueError(f"fit_on {list(fit_on)} names no setting of the calibration rows ({sorted({r['setting'] for r in use})})")
    on = np.array([fit_on is None or r["setting"] in fit_on for r in use], dtype=bool)
    if on.sum() < 10:
        raise ValueError(f"need >= 10 calibration registrations with a pose{'' if fit_on is None else f' in {list(fit_on)}'}, got {int(on.sum())}")
    x = _matrix(use, features)
    y = np.array([float(r["mtre"]) < SUCCESS_MM for r in use], dtype=np.float64)
    if y[on].min() == y[on].max():
        raise ValueError("calibration rows are all right or all wrong: the score cannot be fitted")
    mean, scale, coef, b = fit_logistic(x[on], y[on], l2)
    cal = Calibration(mean, scale, coef, b, 0.5, meta=dict(meta or {}))
    if fit_on is not None:
        cal.meta["fitted_on"] = sorted(fit_on)
    if tuple(features) != tuple(FEATURES):
        cal.meta["features"] = list(features)
    p = np.where(on, cal.p_success(x), 0.0)
    cal.threshold = _threshold_for_precision(p[on], y[on], precision)
    cal.std_scale, cal.std_default, cal.std_floor = _std_tables(use, p >= cal.threshold)
    cal.support = {g: int(sum(1 for r, q in zip(use, p) if r["setting"] == g and q >= cal.threshold)) for g in sorted({r["setting"] for r in use})}
    cal.meta.update(n_rows=int(on.sum()), n_right=int(y[on].sum()), precision_target=precision)
    return cal


def out_of_fold(rows: Sequence[dict[str, Any]], fit_on: Sequence[str] | None, precision: float = 0.99, l2: float = 1.0,
                features: Sequence[str] = FEATURES) -> tuple[int, int]:
    """(right, wrong) refined registrations accepted when each knee's rows (``row["knee"]``:
    its mirrored and other-patient cases too) are scored by a calibration fitted on the
    other knees' rows (``l2``, ``features``: as :func:`fit_calibration`'s)."""
    right = wrong = 0
    use = _usable(rows, features)
    for knee in sorted({r["knee"] for r in use}):
        cal = fit_calibration([r for r in use if r["knee"] != knee], precision, l2, fit_on=fit_on, features=features)
        mine = [r for r in use if r["knee"] == knee and r["setting"] in REFINED and cal.vouches(r["setting"])]
        if not mine:
            continue
        ok = np.array([float(r["mtre"]) < SUCCESS_MM for r in mine])
        said = cal.p_success(_matrix(mine, features)) >= cal.threshold
        right += int(np.sum(said & ok))
        wrong += int(np.sum(said & ~ok))
    return int(right), int(wrong)


def choose_fit_on(rows: Sequence[dict[str, Any]], precision: float = 0.99) -> tuple[tuple[str, ...] | None, dict[str, tuple[int, int]]]:
    """Fit on the refined settings only, or on all rows: refined-only where, leave one
    knee out, it accepts no more wrong refined registrations and at least as many right
    ones, one more of either kind decides (global poses are never vouched for by the
    shipped calibrations, and a model fitted on them spends weights on telling wrong
    global poses apart). Returns the choice and both (right, wrong) counts."""
    counts = {"all": out_of_fold(rows, None, precision), "refined": out_of_fold(rows, REFINED, precision)}
    (ra, wa), (rr, wr) = counts["all"], counts["refined"]
    better = wr <= wa and rr >= ra and (rr, -wr) != (ra, -wa)
    return (REFINED if better else None), counts


def calibrated_sd(row: dict[str, Any], cal: Calibration) -> np.ndarray:
    """(4,) the SDs :func:`kneereg.verify.verify` would report for this row."""
    keys = _groups(row)
    raw = np.array([float(row[f"sd_{c}"]) for c in COMPONENTS])
    scaled = cal.scaled_sd(keys, raw) if np.all(np.isfinite(raw) & (raw > 0)) else None
    if scaled is not None:
        return scaled[1]
    default = _lookup(cal.std_default, keys)
    if default is not None:
        return np.asarray(default[1], dtype=np.float64)
    return np.full(4, np.nan)


def reliability(rows: Sequence[dict[str, Any]], cal: Calibration, min_p: float | None = None) -> dict[str, dict[str, Any]]:
    """Per setting and overall: n, right (mTRE < 5 mm), reported success, precision,
    recall, and the 68% / 95% interval coverage of each component among reported
    successes. Rows without a pose, rows of a setting the calibration does not vouch
    for (:meth:`Calibration.vouches`) and rows the side check refused (``side_ok`` 0)
    count as reported failures (p 0 where it does not score the setting)."""
    t = cal.threshold if min_p is None else float(min_p)
    out: dict[str, dict[str, Any]] = {}
    groups = sorted({r["setting"] for r in rows}) + ["all"]
    for g in groups:
        sel = [r for r in rows if g == "all" or r["setting"] == g]
        right = np.array([float(r["mtre"]) < SUCCESS_MM for r in sel])
        p = np.array([float(cal.p_success(_matrix([r]))[0]) if r in _usable([r]) and cal.scores(r["setting"]) else 0.0 for r in sel])
        said = (p >= t) & np.array([cal.vouches(r["setting"]) and not side_refused(r) for r in sel], dtype=bool)
        cov: dict[str, list[float]] = {}
        for c, k in zip(COMPONENTS, range(4)):
            z = []
            for r, s in zip(sel, said):
                if s:
                    sd = calibrated_sd(r, cal)[k]
                    if np.isfinite(sd) and sd > 0:
                        z.append(abs(float(r[f"err_{c}"])) / sd)
            za = np.asarray(z)
            cov[c] = [float(np.mean(za <= Z68)) if za.size else math.nan, float(np.mean(za <= Z95)) if za.size else math.nan, int(za.size)]
        out[g] = {
            "n": len(sel),
            "right": int(right.sum()),
            "reported": int(said.sum()),
            "precision": float(right[said].mean()) if said.any() else math.nan,
            "recall": float(said[right].mean()) if right.any() else math.nan,
            "coverage": cov,
            "p": p.tolist(),
            "is_right": right.tolist(),
        }
    return out


def reliability_markdown(rel: dict[str, dict[str, Any]], title: str) -> str:
    """The reliability table (precision, recall, interval coverage) as markdown."""
    lines = [
        f"### {title}",
        "",
        "| setting | n | within 5 mm | success=true | precision | recall | 95% cover x / y / depth / rot | 68% cover x / y / depth / rot |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def f(v: float) -> str:
        return "-" if not np.isfinite(v) else f"{v:.0%}"

    for g, r in rel.items():
        c95 = " / ".join(f(r["coverage"][c][1]) for c in COMPONENTS)
        c68 = " / ".join(f(r["coverage"][c][0]) for c in COMPONENTS)
        lines.append(f"| {g} | {r['n']} | {r['right']} | {r['reported']} | {f(r['precision'])} | {f(r['recall'])} | {c95} | {c68} |")
    return "\n".join(lines) + "\n"


def reliability_figure(rel: dict[str, dict[str, Any]], rows: Sequence[dict[str, Any]], cal: Calibration, path: str) -> None:
    """Calibration plot (predicted vs observed success rate; the settings the calibration
    scores) and z-score histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io.atomic import atomic_path

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    scored = np.array([cal.scores(r["setting"]) for r in rows], dtype=bool)
    rows = [r for r, s in zip(rows, scored) if s]
    p = np.asarray(rel["all"]["p"])[scored]
    y = np.asarray(rel["all"]["is_right"], dtype=float)[scored]
    bins = np.linspace(0, 1, 6)
    idx = np.clip(np.digitize(p, bins) - 1, 0, len(bins) - 2)
    xs, ys, ns = [], [], []
    for b in range(len(bins) - 1):
        m = idx == b
        if m.any():
            xs.append(p[m].mean())
            ys.append(y[m].mean())
            ns.append(int(m.sum()))
    ax[0].plot([0, 1], [0, 1], "k--", lw=1)
    ax[0].scatter(xs, ys, s=[20 + 4 * n for n in ns])
    for a, b_, n in zip(xs, ys, ns):
        ax[0].annotate(str(n), (a, b_), textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax[0].axvline(cal.threshold, color="r", lw=1, label=f"threshold {cal.threshold:.2f}")
    ax[0].set(xlabel="predicted p_success", ylabel="observed share within 5 mm", title="calibration", xlim=(0, 1), ylim=(-0.02, 1.02))
    ax[0].legend(loc="upper left")
    zs: dict[str, list[float]] = {c: [] for c in COMPONENTS}
    for r, pp in zip(rows, p):
        if pp >= cal.threshold:
            sd = calibrated_sd(r, cal)
            for k, c in enumerate(COMPONENTS):
                if np.isfinite(sd[k]) and sd[k] > 0:
                    zs[c].append(float(r[f"err_{c}"]) / sd[k])
    for c in COMPONENTS:
        if zs[c]:
            ax[1].hist(np.clip(zs[c], -5, 5), bins=20, range=(-5, 5), histtype="step", label=c)
    ax[1].axvline(-Z95, color="k", lw=0.8, ls="--")
    ax[1].axvline(Z95, color="k", lw=0.8, ls="--")
    ax[1].set(xlabel="error / calibrated SD (rotation: |angle| / SD)", ylabel="registrations", title="z-scores of reported successes")
    ax[1].legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


__all__ = ["REFINED", "choose_fit_on", "out_of_fold", "fit_calibration", "fit_logistic", "reliability", "reliability_markdown", "reliability_figure", "calibrated_sd"]
