"""force_limit's release for a fall from the cap (control.force_limit.release_cap_rate_N_per_s; controller/law.py
ForceLimitLaw._cap_fall_force).

Where a feature the cap bounds runs off the part (the sharp step's raised level at the part's end), the force falls from
the cap with the path in charge. J^T F of the reading, as old as the sensor chain (sensor_delay_s) and acting (delay +
1/2) periods later, compensates a force no longer there, and the surplus pushes the motors past the path. While the
reading's 20 Hz mean falls faster than the key, armed by the limit in charge and disarmed back near the nominal, the
force J^T F compensates is lowered by the mean's rate times that age. Off by default (docs/robust_control.md, "A release
for a fall from the cap").
"""

import math

import pytest
from conftest import CONFIGS

from controller.law import RobotState, make_law
from grind.cli import main
from grind.sim import simulate
from hil_core.config_load import load_config

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
KEY = "control.force_limit.release_cap_rate_N_per_s"
STEP = "workpiece.features=[{kind: step, at_mm: 15, height_mm: 0.6, edge_mm: 0.2}]"
F_NOM, F_NMAX = 60.0, 150.0


def _law(*overrides):
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [f"{KEY}=2200", *overrides]))
    law.zs = 0.0  # in contact
    return law


def _settle(law, F0, w, n=400):
    """n readings at F0 with the limit's weight w; the last reading's time."""
    dt = law.period
    for k in range(n):
        assert law._cap_fall_force(k * dt, F0, dt, w, F0) == F0
    return (n - 1) * dt


@pytest.mark.parametrize("rate", [-3000.0, -6000.0])
def test_a_fall_from_the_cap_lowers_j_t_f_by_the_means_rate_times_the_age(rate):
    """Settled at the cap (140 N, the limit in charge), then a ramp down at `rate` with the path in charge: from a
    settled first-order mean (b = 1 - exp(-2 pi 20 Hz T)) the mean's step over reading k is rate T (1 - (1 - b)^k) and
    the mean rate T (k - (1 - b) / b (1 - (1 - b)^k)) past 140 N; the force J^T F compensates is the given one plus
    that rate times (sensor_delay_s + 1.5 T), exactly where the rate is past 2200 N/s and the mean over F_nom + 8 N,
    else the given one."""
    law = _law()
    T = law.period
    b = 1.0 - math.exp(-2.0 * math.pi * 20.0 * T)
    age = law.sensor_delay_s + 1.5 * T
    assert age > 2e-3  # the sensor chain's 1.9 ms and the command's 1.5 periods
    t0 = _settle(law, 140.0, 1.0)
    got, expected = [], []
    for k in range(1, 61):
        F = 140.0 + rate * T * k
        Fn_comp = F - 1.0  # (what the law would compensate otherwise, e.g. the delay compensation's)
        got.append(law._cap_fall_force(t0 + k * T, F, T, 0.0, Fn_comp))
        r = rate * (1.0 - (1.0 - b) ** k)
        mean = 140.0 + rate * T * (k - (1.0 - b) / b * (1.0 - (1.0 - b) ** k))
        expected.append(max(Fn_comp + r * age, 0.0) if -r > 2200.0 and mean >= F_NOM + 8.0 else Fn_comp)
    assert got == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert sum(g < e for g, e in zip(got, [140.0 + rate * T * k - 1.0 for k in range(1, 61)], strict=True)) >= 10


def test_no_release_without_the_cap_slowly_or_back_at_the_nominal():
    """Not from a loaded contact the limit was never in charge of (the pit's near wall is release_rate_N_per_s's),
    not on a fall slower than the key (a lump's far flank: ~1.4 kN/s on the preset), not with the limit in charge,
    not once the mean is back within release_cap_drop_N of the nominal, nor after a loss of contact."""
    dt = 1e-3

    def ramp(law, t0, F0, rate, n, w=0.0):
        return [law._cap_fall_force(t0 + k * dt, F0 + rate * dt * k, dt, w, F0 + rate * dt * k) !=
                F0 + rate * dt * k for k in range(1, n + 1)]

    law = _law()
    assert not any(ramp(law, _settle(law, 140.0, 0.0), 140.0, -6000.0, 20))  # never capped
    law = _law()
    assert not any(ramp(law, _settle(law, 140.0, 1.0), 140.0, -1500.0, 50))  # slow
    law = _law()
    assert not any(ramp(law, _settle(law, 140.0, 1.0), 140.0, -6000.0, 10, w=1.0))  # the limit's
    law = _law()
    t0 = _settle(law, 140.0, 1.0)
    assert not any(ramp(law, t0, 140.0, -500.0, 160))  # slowly back on the flat: disarmed there
    assert not any(ramp(law, t0 + 0.16, 60.0, 0.0, 100))
    assert not any(ramp(law, t0 + 0.26, 60.0, -6000.0, 9))
    law = _law()
    t0 = _settle(law, 140.0, 1.0)
    law.zs = None
    law._cap_fall_force(t0 + dt, 0.0, dt, 0.0, 0.0)  # the contact lost
    law.zs = 0.0
    assert not any(ramp(law, t0 + dt, 140.0, -6000.0, 10))
    law = _law()
    assert any(ramp(law, _settle(law, 140.0, 1.0), 140.0, -6000.0, 10))  # (and armed, it is one)


def test_off_by_default_and_the_shift_is_unchanged_but_for_j_t_f():
    """Off by default; on, only the force J^T F compensates differs, and by the release's own figure."""
    base = make_law(load_config(CONFIGS / INDUSTRIAL, []))
    assert base.release_cap_rate_N_per_s is None
    on = _law()
    on.zs = None
    s = RobotState(1.0, 0.3, 1.2, 0.0, 0.0, 40.0, 14.0)
    out_off = base._shift(s, base.period, 0.6, 0.0, 0.6001, 0.0, 40.0)
    out_on = on._shift(s, on.period, 0.6, 0.0, 0.6001, 0.0, 40.0)
    assert out_on == pytest.approx(out_off, rel=1e-12) and not on.cap_falling


@pytest.mark.parametrize("scale", [1.0, 0.4])
def test_a_fall_takes_that_share_of_the_integrals_push_out_at_its_first_cycle(scale):
    """release_cap_integral_scale: at the fall's first cycle the position integral's push along n into the part is
    (1 - scale) of itself (n^T Lambda ki I, the law's own push), along n only (its tangential part as it was); at
    the later cycles of the same fall nothing more; a push that pulls back is left."""
    law = _law(f"control.force_limit.release_cap_integral_scale={scale}")
    q = (0.3, 1.2)
    nx, ny = law.frame.nx, law.frame.ny
    law._ix, law._iy = 4e-4 * nx + 1e-4 * (-ny), 4e-4 * ny + 1e-4 * nx  # along n into the part, and a tangential part
    push = law.integral_normal_push_N(*q)
    assert push > 1.0
    tangential = -law._ix * ny + law._iy * nx
    T = law.period
    t0 = _settle(law, 140.0, 1.0)
    k = 1
    while not law.cap_falling:
        F = 140.0 - 6000.0 * T * k
        law._cap_fall_force(t0 + k * T, F, T, 0.0, F, q)
        k += 1
    assert law.integral_normal_push_N(*q) == pytest.approx((1.0 - scale) * push, rel=1e-9, abs=1e-9)
    assert law.cap_fall_integral_taken_N == pytest.approx(scale * push, rel=1e-9)
    assert -law._ix * ny + law._iy * nx == pytest.approx(tangential, rel=1e-12)
    after = law.integral_normal_push_N(*q)
    law._cap_fall_force(t0 + k * T, 140.0 - 6000.0 * T * k, T, 0.0, 0.0, q)
    assert law.cap_falling and law.integral_normal_push_N(*q) == pytest.approx(after, rel=1e-12, abs=1e-12)
    law = _law(f"control.force_limit.release_cap_integral_scale={scale}")
    law._ix, law._iy = -4e-4 * nx, -4e-4 * ny  # pulling back
    assert law._take_integral_push(*q, scale) == 0.0 and law._ix == pytest.approx(-4e-4 * nx)


def _step(*overrides):
    cfg = load_config(CONFIGS / INDUSTRIAL, ["scenario.passes=1", STEP, *overrides])
    return simulate(cfg).metrics


# the cap gain with the prediction and the spindle's cancellation with the lower margins (docs/robust_control.md, "A
# delay-aware cap gain", "The spindle's ripple cancelled by an adaptive feedforward"): the cap holds ~140 N on the
# step's raised level, and where that runs off the part the tool goes past the path
COMBINED = ["control.force_limit.cap_gain=3", "control.force_limit.cap_gain_prediction=1",
            "control.force_limit.cap_gain_surface_mm_s=12", "control.force_limit.cap_gain_recede_mm_s=5",
            "control.force_limit.spindle_cancel=true", "control.force_limit.spindle_cancel_harmonics=1",
            "control.force_limit.spindle_cancel_path_gain=[0.3,0.04]",
            "control.force_limit.spindle_cancel_path_phase_deg=[-105,-135]",
            "control.force_limit.spindle_cancel_at_cap_only=true", "control.force_limit.spindle_cancel_gain_per_s=5",
            "control.force_limit.spindle_cancel_excursion_max_pct=10", "control.force_limit.ripple_margin_gain=0.5",
            "control.force_limit.margin_N=4"]


@pytest.mark.parametrize("delay", [1, 2])
def test_the_release_keeps_the_steps_end_within_the_gouge_target(delay):
    """Measured (docs/robust_control.md): with the combination above the step's end gouges past 0.05 mm at one and two
    cycles of delay (0.083 / 0.070 mm); with the release at 1.5 kN/s it stays within it (0.028 / 0.020 mm), and the
    cut on the raised level is the same."""
    d = f"plant.command_delay_cycles={delay}"
    off, on = _step(d, *COMBINED), _step(d, *COMBINED, f"{KEY}=1500")
    assert off["gouge_max_mm"] > 0.05
    assert on["gouge_max_mm"] <= 0.05 and on["contact_loss_ms"] == 0.0
    assert on["feature_removed_vs_allowed"] == pytest.approx(off["feature_removed_vs_allowed"], abs=0.01)


@pytest.mark.parametrize("key,value", [(KEY, "0"), (KEY, "-5"), (KEY, "abc"),
                                       ("control.force_limit.release_cap_drop_N", "-1"),
                                       ("control.force_limit.release_cap_integral_scale", "1.5")])
def test_bad_values_exit_2_naming_the_key(key, value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert key in err and len(err.strip().splitlines()) == 1


def test_it_needs_the_regulated_nominal_and_the_integral_share_the_release(capsys):
    assert main(["sim", str(CONFIGS / "paper_case3_lump_1mm.yaml"), "--set", f"{KEY}=2200"]) == 2
    assert KEY in capsys.readouterr().err
    share = "control.force_limit.release_cap_integral_scale"
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"{share}=0.5"]) == 2
    assert share in capsys.readouterr().err
