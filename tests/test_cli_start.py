"""The CLI builds only the command it runs: light commands never import torch, and
the top-level listing's one-line help is each command's own."""

from __future__ import annotations

import subprocess
import sys

from kneereg.cli import COMMANDS, build_parser


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys; print(' '.join(sys.modules))"], check=True, capture_output=True, text=True)
    return set(out.stdout.split())


def test_help_and_render_parser_do_not_import_torch() -> None:
    help_run = "from kneereg.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass"
    mods = _modules_after("import contextlib, io\nwith contextlib.redirect_stdout(io.StringIO()):\n    " + help_run.replace("\n", "\n    "))
    assert "torch" not in mods and "scipy" not in mods, sorted(m for m in mods if m.split(".")[0] in ("torch", "scipy"))
    assert "numpy" not in mods, "kneereg --help imported numpy"
    mods = _modules_after("from kneereg.cli import build_parser\nbuild_parser('render').parse_args(['render', 'ct.nii.gz', '--out', 'x.png'])")
    assert "torch" not in mods and "scipy" not in mods


def test_package_names_resolve_on_first_use() -> None:
    """``import kneereg`` loads nothing heavy; its public names still resolve, unknown
    ones raise AttributeError."""
    assert "numpy" not in _modules_after("import kneereg")
    mods = _modules_after("import kneereg\nassert kneereg.Pose.__name__ == 'Pose' and callable(kneereg.solve_pnp)\n"
                          "from kneereg import Volume, __version__\nassert isinstance(__version__, str)")
    assert "kneereg.geometry" in mods and "kneereg.pnp" in mods
    import kneereg

    assert set(kneereg.__all__) <= set(dir(kneereg))
    try:
        kneereg.no_such_name  # noqa: B018
    except AttributeError as e:
        assert "no_such_name" in str(e)
    else:
        raise AssertionError("kneereg.no_such_name did not raise")


def test_listing_help_is_each_commands_own() -> None:
    full = build_parser(None)
    sub = next(a for a in full._actions if a.__class__.__name__ == "_SubParsersAction")
    own = {c.dest: c.help for c in sub._choices_actions}
    assert {name: text for name, _, _, text in COMMANDS} == own


def test_each_command_parses_its_own_options_only_when_chosen() -> None:
    p = build_parser("render")
    a = p.parse_args(["render", "ct.nii.gz", "--out", "x.png", "--view", "lateral"])
    assert a.view == "lateral" and a.command == "render"


def test_render_of_a_nifti_keeps_pydicom_out_yet_importable(tmp_path) -> None:
    """``kneereg render`` of a NIfTI never imports pydicom (nibabel would, for DICOM header
    extensions kneereg does not read: ~0.4 s of start-up), and pydicom still imports after
    it, for DICOM series."""
    import nibabel as nib
    import numpy as np

    nib.save(nib.Nifti1Image(np.full((24, 24, 24), 40, np.int16), np.diag([2.0, 2.0, 2.0, 1.0])), tmp_path / "ct.nii.gz")
    run = (f"from kneereg.cli import main\nassert main(['render', {str(tmp_path / 'ct.nii.gz')!r}, '--out', {str(tmp_path / 'drr.png')!r}]) == 0\n"
           "import sys\nprint('PYDICOM', 'pydicom' in sys.modules)\nimport pydicom\nprint('IMPORTED', pydicom.__name__)")
    out = subprocess.run([sys.executable, "-c", run], check=True, capture_output=True, text=True).stdout
    assert "PYDICOM False" in out and "IMPORTED pydicom" in out, out
    assert (tmp_path / "drr.png").stat().st_size > 0


def test_register_merge_mm_flag_is_the_registrars_option() -> None:
    """``--merge-mm MM`` sets ``merge_mm``, 0 turns it off explicitly (None), and no flag
    leaves it to the calibration (the keyword is not passed)."""
    from kneereg.cli import _registrar_options

    p = build_parser("register")
    base = ["register", "--ct", "ct.nii.gz", "--labels", "labels.nii.gz", "--xray", "x.png", "--out", "pose.json"]
    assert _registrar_options(p.parse_args(base + ["--merge-mm", "2"]))["merge_mm"] == 2.0
    assert _registrar_options(p.parse_args(base + ["--merge-mm", "0"]))["merge_mm"] is None
    assert "merge_mm" not in _registrar_options(p.parse_args(base))
