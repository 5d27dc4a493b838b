"""The evaluation command (kneereg.evaluate): where its tables go."""

from kneereg.cli import main

TINY = ["bones=[patella]", "unseen_patients=1", "seen_patients=0", "poses_per_patient=1", "views=[1]", "refine=false",
        "figures=false", "identity_model=", "phantom_spacing=2.0", "progress=false"]


def test_out_dir_flag_wins_over_the_configs_out_dir(tmp_path):
    """``kneereg evaluate --out-dir D`` writes Table 1 to D even when the config names
    another ``out_dir`` (the flag was once read by the capture-range study only, and the
    tables silently went to the config's directory)."""
    cfg = tmp_path / "eval.yaml"
    cfg.write_text(f"out_dir: {tmp_path / 'from_config'}\n")
    assert main(["evaluate", "--config", str(cfg), "--out-dir", str(tmp_path / "from_flag"), *TINY]) == 0
    assert (tmp_path / "from_flag" / "table1.md").is_file() and (tmp_path / "from_flag" / "cases.csv").is_file()
    assert not (tmp_path / "from_config").exists()
    assert main(["evaluate", "--config", str(cfg), *TINY]) == 0  # without the flag the config decides
    assert (tmp_path / "from_config" / "table1.md").is_file()
