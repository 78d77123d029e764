import pytest

from hil_core.config import GrindingConfig
from plant_emulator.contact import ContactParams

C = ContactParams.from_config(GrindingConfig(), 0.02)


@pytest.mark.parametrize("depth_mm, fn_N", [(0.145, 60.4), (0.245, 88.4), (1.145, 298.0)])
def test_default_parameters_reproduce_the_papers_forces(depth_mm, fn_N):
    assert C.forces(depth_mm)[0] == pytest.approx(fn_N, abs=0.6)


def test_split_and_tangential_force_at_nominal_cut():
    s = C.split(0.145)
    assert s["cutting_N"] == pytest.approx(25.2, abs=0.1)
    assert s["rubbing_N"] == pytest.approx(22.8, abs=0.1)
    assert s["ploughing_N"] == pytest.approx(12.3, abs=0.1)
    Fn, Ft = C.forces(0.145)
    assert Ft == pytest.approx(23.8, abs=0.1)
    assert 0.3 < Ft / Fn < 0.5


def test_no_contact_no_force_and_inverse():
    assert C.forces(0.0) == (0.0, 0.0) and C.forces(-0.3) == (0.0, 0.0)
    assert C.depth_for_force(150.0) == pytest.approx(0.49, abs=0.005)
    for f in (1.0, 60.0, 500.0):
        assert C.forces(C.depth_for_force(f))[0] == pytest.approx(f)


def test_stiffness_is_the_derivative():
    d, eps = 0.145, 1e-6
    num = (C.forces(d + eps)[0] - C.forces(d - eps)[0]) / (2 * eps) * 1e3
    assert C.stiffness_N_per_m(d) == pytest.approx(num, rel=1e-5)
    assert C.stiffness_N_per_m(d) == pytest.approx(3e5, rel=0.03)


def test_feed_speed_scales_cutting_and_ploughing_only():
    fast = ContactParams.from_config(GrindingConfig(), 0.04)
    assert fast.A == pytest.approx(2 * C.A)
    assert fast.Bn_plough == pytest.approx(2 * C.Bn_plough)
    assert fast.Bn_rub == pytest.approx(C.Bn_rub)
