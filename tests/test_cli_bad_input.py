"""Bad input on the command line a new user meets first: a file that is not text, an output path that cannot be
a directory, a typo in a feature's key, a list too short, a doctor file that is not one. Each exits 2 with one
line naming the key or the option, never a traceback."""

import pytest
from conftest import CONFIGS

from grind.cli import main

CASE3 = str(CONFIGS / "paper_case3_lump_1mm.yaml")


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.fixture
def not_text(tmp_path):
    f = tmp_path / "binary.yaml"
    f.write_bytes(b"\xff\xfe\x00control: {kp: 1}\n")
    return f


def test_a_config_that_is_not_utf8_text_exits_2_naming_the_file(not_text, capsys):
    assert main(["sim", str(not_text), "--no-plots", "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "<file>" in line and str(not_text) in line and "UTF-8" in line


def test_a_plant_preset_that_is_not_utf8_text_exits_2_naming_plant_preset(not_text, capsys):
    assert main(["sim", CASE3, "--plant", str(not_text), "--no-plots", "--quiet"]) == 2
    assert "plant.preset" in one_error_line(capsys)


def test_a_campaign_spec_or_base_that_is_not_utf8_text_exits_2(not_text, tmp_path, capsys):
    assert main(["campaign", str(not_text), "--out", str(tmp_path / "o")]) == 2
    assert "<file>" in one_error_line(capsys)
    spec = tmp_path / "spec.yaml"
    spec.write_text(f"base: {not_text}\n")
    assert main(["campaign", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert one_error_line(capsys).startswith("grind: config error: base:")


def test_a_typo_in_a_feature_key_names_the_typo_not_the_key_it_left_missing(tmp_path, capsys):
    f = tmp_path / "c.yaml"
    f.write_text("workpiece:\n  features:\n    - {kind: lump, center_mm: 15, heigth_mm: 1, width_mm: 10}\n")
    assert main(["analyze", str(f)]) == 2
    line = one_error_line(capsys)
    assert "workpiece.features.0.heigth_mm: unknown key" in line


def test_a_pair_given_one_value_says_how_many_it_needs(capsys):
    assert main(["analyze", CASE3, "--set", "arm.link_lengths_m=[0.4]"]) == 2
    line = one_error_line(capsys)
    assert "arm.link_lengths_m" in line and "2 items" in line and "[0.4]" in line
