"""The plant elements' registry (hil_core/plant_elements.py): the config's plant.<element> sections, the
model's parameters and the data's state come from it, laid out as the physics kernel reads them; an
element registered in one place (here, in the test) is validated, checked, listed and documented."""

import inspect
import json

import pytest
from conftest import CONFIGS
from pydantic import Field

from grind.elements_cli import element_listing
from hil_core.config import Config, ConfigError
from hil_core.config_load import config_from_dict, load_config
from hil_core.plant_elements import ELEMENTS, enabled, kernel_elements, register
from plant_emulator import kernel as kn
from plant_emulator.elements import drive, joint, process, sensor
from plant_emulator.plant import PlantData, PlantModel
from protocol.registry import Section
from tools.config_reference import rows

SWITCHES = [kn.DRIVE_ON, kn.JOINTS_ON, kn.SENSOR_ON, kn.PROCESS_ON]


def test_the_built_in_elements_are_the_plant_sections_and_all_off_by_default():
    assert set(ELEMENTS.names()) == {"sensor", "drive", "joints", "calibration", "process"}
    cfg = Config()
    for v in ELEMENTS:
        assert isinstance(getattr(cfg.plant, v.name), v.section)
        assert not enabled(v, v.section()), v.name  # the defaults: the ideal plant
        assert v.description and v.keys()


def test_the_industrial_preset_turns_every_element_on_and_ideal_none():
    on = {v.name: enabled(v, getattr(load_config(CONFIGS / "case3_1khz_tuned.yaml", ["plant.preset=industrial"]).plant,
                                     v.name)) for v in ELEMENTS}
    assert on == dict.fromkeys(on, True)
    ideal = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["plant.preset=ideal"]).plant
    assert not any(enabled(v, getattr(ideal, v.name)) for v in ELEMENTS)


def test_the_registry_lays_the_parameters_out_where_the_kernel_reads_them():
    els = kernel_elements()
    assert [v.name for v in els] == ["drive", "joints", "sensor", "process"]
    start = kn.DP0
    for v, p0 in zip(els, (kn.DP0, kn.JP0, kn.SP0, kn.PP0), strict=True):
        assert start == p0, v.name
        start += v.hook("n_params")
    assert start == kn.N_PARAMS
    assert SWITCHES == list(range(kn.DRIVE_ON, kn.DRIVE_ON + len(els)))  # one switch per element, in that order
    kernel_args = list(inspect.signature(kn.plant_period).parameters)
    assert all(v.hook("data_slot") in kernel_args for v in els)


@pytest.mark.parametrize(("sets", "switches"), [
    ([], [0.0, 0.0, 0.0, 0.0]),
    (["plant.sensor.noise_std_N=0.3"], [0.0, 0.0, 1.0, 0.0]),
    (["plant.joints.coulomb_Nm=[1.0,1.0]", "plant.process.grinding_ratio=30"], [0.0, 1.0, 0.0, 1.0]),
    (["plant.preset=industrial"], [1.0, 1.0, 1.0, 1.0]),
])
def test_the_model_switches_and_parameters_come_from_each_elements_builders(sets, switches):
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["plant.kernel=python", *sets])
    m = PlantModel.from_config(cfg)
    P, pl = m.params, cfg.plant
    assert [P[kn.GP0 + i] for i in SWITCHES] == switches
    dt = cfg.control.period_s / cfg.substeps
    assert P[kn.DP0:kn.JP0] == drive.params(pl.drive, dt)
    assert P[kn.JP0:kn.SP0] == joint.params(pl.joints)
    assert P[kn.SP0:kn.PP0] == sensor.params(pl.sensor, pl.physics_rate_hz, cfg.control.period_s)
    assert P[kn.PP0:kn.N_PARAMS] == process.params(pl.process, cfg.grinding, m.timeline.total_s)
    d = PlantData(m, cfg)
    g1, g2 = d.tau_delivered
    assert d.ds == drive.initial_state(g1, g2)
    assert d.js == joint.initial_state(m.element_params["joints"], d.q1, d.q2, g1, g2)
    assert d.ps == process.initial_state()
    ss = sensor.initial_state(m.element_params["sensor"], d.Fx, d.Fy)
    assert d.ss[:sensor.NOISE_I] == ss[:sensor.NOISE_I] and d.ss[sensor.RING:] == ss[sensor.RING:]


class ThermalConfig(Section):
    """A test element without a kernel part: a joint temperature, checked against the arm's limit."""

    temperature_C: float = Field(20.0, ge=-40.0, le=200.0, description="C, the joints' temperature")


def _check_thermal(cfg):
    if cfg.plant.thermal.temperature_C > 120.0 and cfg.plant.joints.coulomb_Nm == (0.0, 0.0):
        raise ConfigError("plant.thermal.temperature_C", "above 120 C needs joint friction (plant.joints)")


@pytest.fixture
def thermal():
    register("thermal", section=ThermalConfig, enabled=lambda s: s.temperature_C != 20.0, check=_check_thermal,
             description="joint temperature (a test element)")
    yield
    ELEMENTS.unregister("thermal")


def test_an_element_registered_elsewhere_is_a_plant_section_checked_listed_and_documented(thermal):
    cfg = config_from_dict({"plant": {"thermal": {"temperature_C": 60.0}}})
    assert cfg.plant.thermal.temperature_C == 60.0
    assert enabled(ELEMENTS.get("thermal"), cfg.plant.thermal)
    assert Config().plant.thermal.temperature_C == 20.0  # its defaults when the config does not name it
    with pytest.raises(ConfigError) as e:
        config_from_dict({"plant": {"thermal": {"temperature_C": 300.0}}})
    assert e.value.key == "plant.thermal.temperature_C"
    with pytest.raises(ConfigError) as e:
        config_from_dict({"plant": {"thermal": {"temperature_C": 150.0}}})
    assert str(e.value) == "plant.thermal.temperature_C: above 120 C needs joint friction (plant.joints)"
    assert config_from_dict({"plant": {"thermal": {"temperature_C": 150.0}, "joints": {"coulomb_Nm": [1, 1]}}})
    listed = {e["name"]: e for e in element_listing(cfg.plant)}
    assert listed["thermal"]["enabled"] and not listed["thermal"]["kernel"] and not listed["sensor"]["enabled"]
    assert listed["thermal"]["keys"][0]["key"] == "plant.thermal.temperature_C"
    assert ("plant.thermal.temperature_C", "20.0", ">= -40, <= 200", "C, the joints' temperature") in list(rows(Config))
    # the plant model does not care: the kernel's layout is the same
    assert len(PlantModel.from_config(config_from_dict({"plant": {"kernel": "python"}})).params) == kn.N_PARAMS


def test_an_elements_kernel_hooks_come_together_and_enabled_is_required():
    with pytest.raises(ValueError, match="kernel hooks need"):
        register("half", section=ThermalConfig, enabled=lambda s: False, params=lambda *a: [])
    with pytest.raises(ValueError, match="enabled"):
        register("blind", section=ThermalConfig)
    assert "half" not in ELEMENTS and "blind" not in ELEMENTS


def test_grind_elements_lists_them_and_what_a_preset_turns_on(capsys):
    from grind.cli import main

    assert main(["elements", "--plant", "industrial"]) == 0
    out = capsys.readouterr().out
    for v in ELEMENTS:
        assert f"\n{v.name} (on): {v.description}" in "\n" + out
        assert all(f"    {key} = " in out for key in (f"plant.{v.name}.{k}" for k in v.keys()))
    assert main(["elements", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)["elements"]
    assert {e["name"]: e["kernel"] for e in listing} == {"calibration": False, "drive": True, "joints": True,
                                                        "process": True, "sensor": True}
    assert all(e["enabled"] is None for e in listing)
    assert main(["elements", "--plant", "no_such_preset"]) == 2
    assert "plant.preset: unknown preset 'no_such_preset'" in capsys.readouterr().err
