"""Plant presets (configs/plants/*.yaml): selectable by `--plant NAME` on every command that loads a config
and by `plant.preset` in a config; the config's own plant keys win; bad element keys exit 2 naming the key."""

import json

import pytest
from conftest import CONFIGS

from grind.cli import build_parser, main
from hil_core.config_load import config_from_dict, load_config

CASE3 = CONFIGS / "paper_case3_lump_1mm.yaml"


def test_industrial_preset_switches_every_element_on():
    pl = load_config(CASE3, ["plant.preset=industrial"]).plant
    assert pl.preset == "industrial"
    assert pl.sensor.active and pl.drive.active and pl.joints.friction and pl.joints.elastic
    assert pl.calibration.active and pl.process.active
    assert pl.sensor.lowpass_hz == 250.0 and pl.sensor.latency_s == 0.001 and pl.joints.static_Nm == (1.37, 0.65)


def test_ideal_preset_and_no_preset_are_the_same_plant():
    a = load_config(CASE3, ["plant.preset=ideal"]).plant.model_dump()
    b = load_config(CASE3).plant.model_dump()
    a.pop("preset"), b.pop("preset")
    assert a == b
    pl = load_config(CASE3).plant
    assert not (pl.sensor.active or pl.drive.active or pl.joints.friction or pl.joints.elastic
                or pl.calibration.active or pl.process.active)


def test_the_configs_own_plant_keys_win_over_the_preset(tmp_path):
    cfg = load_config(CASE3, ["plant.preset=industrial", "plant.sensor.noise_std_N=0",
                              "plant.joints.stiffness_Nm_per_rad=null", "plant.joints.backlash_arcmin=[0, 0]"])
    assert cfg.plant.sensor.noise_std_N == 0.0 and cfg.plant.sensor.lowpass_hz == 250.0
    assert not cfg.plant.joints.elastic and cfg.plant.joints.coulomb_Nm == (1.02, 0.48)
    # a preset by path, relative to the config, as an include key in the file
    (tmp_path / "mine.yaml").write_text("plant:\n  sensor: {latency_s: 0.002}\n")
    (tmp_path / "c.yaml").write_text("plant:\n  preset: mine.yaml\n  physics_rate_hz: 20000\n")
    assert load_config(tmp_path / "c.yaml").plant.sensor.latency_s == 0.002


def test_plant_flag_on_every_command():
    p = build_parser()
    for argv in (["sim", "c.yaml"], ["analyze", "c.yaml"], ["plant", "c.yaml"], ["controller", "c.yaml"],
                 ["up", "c.yaml"], ["sweep", "c.yaml", "--vary", "control.kn=1,2", "--out", "o"]):
        try:
            args = p.parse_args([*argv, "--set", "control.kn=3", "--plant", "industrial"])
        except SystemExit:  # a command with other required arguments: the flag itself must parse
            pytest.fail(f"{argv[0]} does not take --plant")
        assert args.set[-1] == "plant.preset=industrial" and "control.kn=3" in args.set, argv[0]


def test_grind_sim_with_plant_industrial(tmp_path, capsys):
    rc = main(["sim", str(CASE3), "--plant", "industrial", "--set", "scenario.pass_duration_s=0.1", "--no-plots",
               "--quiet", "--out", str(tmp_path)])
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["config"]["plant"]["preset"] == "industrial" and m["config"]["plant"]["drive"]["bandwidth_hz"] == 1500.0


@pytest.mark.parametrize("override, key", [
    ("plant.preset=nonsense", "plant.preset"),
    ("plant.sensor.sample_rate_hz=3000", "plant.sensor.sample_rate_hz"),  # does not divide 20 kHz
    ("plant.sensor.latency_s=0.00001", "plant.sensor.latency_s"),  # not a whole sub-step
    ("plant.sensor.lowpass_hz=600", "plant.sensor.lowpass_hz"),  # above Nyquist of a 1 kHz sensor
    ("plant.joints.static_Nm=[1, 1]", "plant.joints"),  # below coulomb_Nm (set to 2 below)
    ("plant.joints.stiffness_Nm_per_rad=[1e9, 1e9]", "plant.joints.stiffness_Nm_per_rad"),  # too stiff to integrate
    ("plant.drive.damping=0", "plant.drive.damping"),
    ("plant.joints.backlash_arcmin=[1, 1]", "plant.joints"),  # needs two-mass joints
    ("plant.kernel=fortran", "plant.kernel"),
    ("plant.joints.friction_model=dahl", "plant.joints.friction_model"),
    ("plant.joints.lugre_stiffness_Nm_per_rad=[1e8, 1e4]", "plant.joints.lugre_stiffness_Nm_per_rad"),  # too stiff
    ("plant.joints.lugre_damping_Nms_per_rad=[1e5, 1]", "plant.joints.lugre_damping_Nms_per_rad"),
    ("plant.joints.lugre_stiffness_Nm_per_rad=[0, 1e4]", "plant.joints.lugre_stiffness_Nm_per_rad"),
    ("plant.calibration.surface_tilt_deg=45", "plant.calibration.surface_tilt_deg"),
    ("plant.process.grinding_ratio=-1", "plant.process.grinding_ratio"),
])
def test_bad_element_keys_exit_2_naming_the_key(override, key, capsys):
    extra = ["--set", "plant.joints.coulomb_Nm=[2, 2]"] if "static" in override or "lugre" in override else []
    if "lugre_" in override:
        extra += ["--set", "plant.joints.friction_model=lugre"]
    rc = main(["sim", str(CASE3), "--set", override, *extra, "--no-plots", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and key in err[0], err


def test_a_preset_holds_only_a_plant_section(tmp_path):
    (tmp_path / "bad.yaml").write_text("control: {kn: 1}\n")
    with pytest.raises(Exception, match="plant.preset"):
        config_from_dict({"plant": {"preset": "bad.yaml"}}, base_dir=tmp_path)
