"""The registrar's options (kneereg.options): keywords laid over the dataclasses, checks."""

import pytest

from kneereg.options import REFINE_DEFAULTS, SPIN_DEFAULTS, MatchOptions, ScheduleOptions, SolveOptions, split_options


def test_keywords_go_to_their_stage_and_win_over_the_dataclass() -> None:
    m, s, sc = split_options(None, SolveOptions(threshold_px=2.0), ScheduleOptions(hypotheses=2, refine=True),
                             {"hypotheses": 1, "n_points": 512, "ransac_iterations": 100})
    assert (m.n_points, m.matching) == (512, "top1")
    assert (s.threshold_px, s.ransac_iterations) == (2.0, 100)
    assert (sc.hypotheses, sc.refine) == (1, True)  # the keyword wins, the rest of the dataclass stays
    assert sc.spin_deg == SPIN_DEFAULTS


def test_refine_options_are_laid_over_the_defaults_and_normalised() -> None:
    sc = ScheduleOptions(refine_options={"psf_px": 1.0, "max_iters": (5, 5, 5)}, spin_deg=[20, 40], last_pass_options=None)
    assert sc.refine_options == {**REFINE_DEFAULTS, "psf_px": 1.0, "max_iters": (5, 5, 5)}
    assert sc.spin_deg == (20.0, 40.0) and sc.last_pass_options == {}
    assert ScheduleOptions(spin_deg=None).spin_deg == ()


@pytest.mark.parametrize("kw, match", [
    ({"bogus": 1}, r"unknown option\(s\) \['bogus'\]"),
])
def test_an_unknown_keyword_names_the_valid_ones(kw, match) -> None:
    with pytest.raises(TypeError, match=match):
        split_options(None, None, None, kw)


@pytest.mark.parametrize("cls, kw, match", [
    (MatchOptions, {"matching": "best"}, "matching"),
    (MatchOptions, {"min_confidence": 1.0}, "min_confidence"),
    (MatchOptions, {"n_points": 0}, "n_points"),
    (SolveOptions, {"threshold_px": 0.0}, "threshold_px"),
    (ScheduleOptions, {"refine_volume": "bone"}, "refine_volume"),
    (ScheduleOptions, {"hypotheses": 0}, "hypotheses"),
    (ScheduleOptions, {"finish": True}, "finish"),
    (ScheduleOptions, {"merge_mm": 0.0}, "merge_mm"),
    (ScheduleOptions, {"merge_mm": float("nan")}, "merge_mm"),
    (ScheduleOptions, {"others_flexion_deg": (0.0, 200.0)}, "others_flexion_deg"),
    (ScheduleOptions, {"display_gamma": -1.0}, "display_gamma"),
    (ScheduleOptions, {"other_bones": "all"}, "other_bones"),
    (ScheduleOptions, {"context_voxel_mm": 0.0}, "context_voxel_mm"),
    (ScheduleOptions, {"refine_options": {"levels_": 1}}, "unknown"),
])
def test_bad_values_name_the_option(cls, kw, match) -> None:
    with pytest.raises(ValueError, match=match):
        cls(**kw)
