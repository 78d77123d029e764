"""control.registration.handover_integral_bleed_restore_s. The hand-over bleed (handover_integral_bleed_per_s,
tests/test_handover_bleed.py) lets go the touch-off's excess push on the flat after the lead-in, which meets the
sharp step's nominal (its window is all that flat), but the lumps' flank starts 2 mm (0.12 s) later and met their cap
with the push gone: the 1 mm lump's cap mean fell 124-134 -> 109-119 N. With the restore the push let go is kept
aside and given back when, within 0.25 s of the hand-over, the force rises over the bleed's band (a feature), so the
lumps meet their flank as without the bleed (docs/robust_control.md, "The touch-off's excess kept aside for the
feature")."""

import pytest
from conftest import CONFIGS, NO_HANDOVER_BLEED

from controller.law import make_law
from grind.cli import main
from grind.sim import simulate
from hil_core.config_load import load_config
from tools.nominal_trace import run, table

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
RESTORE = "control.registration.handover_integral_bleed_restore_s"
# the bleed alone (as measured before the restore; docs/robust_control.md, "The touch-off's excess let go")
BLEED_ALONE = [f"{RESTORE}=null"]
DT = 1e-3


def _law(*overrides):
    law = make_law(load_config(CONFIGS / INDUSTRIAL, list(overrides)))
    law.registration.registered = True
    law._t_last = 0.0
    law._hand_over()  # the touch-off ends at t = 0
    return law


def _cycle(law, mean_force_N, t, push_N=None, i_t=None, engaged=0.0):
    """One cycle of the integral with no position error, the registration's 20 ms mean force at mean_force_N, t s
    after the hand-over (push_N / i_t: set the integral's push along n (N) / its tangential part (m s) first). The
    push along n (N) and the tangential part after it."""
    nx, ny = law.frame.nx, law.frame.ny
    if push_N is not None:
        i_n = push_N / (law.normal_mass_kg * law.ki)
        it = 1e-5 if i_t is None else i_t
        law._ix, law._iy = i_n * nx - it * ny, i_n * ny + it * nx
    law.registration._Fn_avg = mean_force_N
    law._t_last, law._engaged = t, engaged
    law._position_integral(0.0, 0.0, DT)
    return (law._ix * nx + law._iy * ny) * law.normal_mass_kg * law.ki, -law._ix * ny + law._iy * nx


def _bleed(law, N=100, mean_force_N=65.0, push_N=3.0):
    """N cycles of the bleed at mean_force_N from push_N: 5/s x (65 - 61) = 20 N/s, 2 N over 0.1 s; the push left."""
    push = push_N
    for k in range(N):
        push, _ = _cycle(law, mean_force_N, 0.01 + k * DT, push_N=push)
    return push


def test_the_key_is_read_and_on_as_shipped():
    assert _law().bleed_restore_s == 0.25
    assert _law(f"{RESTORE}=0.5").bleed_restore_s == 0.5
    assert _law(*BLEED_ALONE).bleed_restore_s is None


@pytest.mark.parametrize("t", [0.12, 0.25])
def test_what_the_bleed_let_go_comes_back_once_the_force_is_over_the_band(t):
    """Bled from 3 N at 65 N for 0.1 s: 20 N/s x 0.1 s = 2 N let go (1 N left), as without the restore; the force
    over the band's top (nominal + 6 N = 66 N) within the window gives the 2 N back in that cycle, the tangential part
    untouched, and nothing more after (what was kept aside is spent)."""
    law = _law()
    assert _bleed(law) == pytest.approx(1.0, rel=1e-9)
    assert law._bled_aside * law.normal_mass_kg * law.ki == pytest.approx(2.0, rel=1e-9)
    push, i_t = _cycle(law, 66.5, t)
    assert push == pytest.approx(3.0, rel=1e-9)
    assert i_t == pytest.approx(1e-5, rel=1e-9)
    assert law._bled_aside == 0.0
    assert _cycle(law, 80.0, t + DT)[0] == pytest.approx(push, rel=1e-12)


def test_the_bleed_alone_lets_it_go_for_good():
    law = _law(*BLEED_ALONE)
    assert _bleed(law) == pytest.approx(1.0, rel=1e-9)
    assert _cycle(law, 70.0, 0.15)[0] == pytest.approx(1.0, rel=1e-9)


def test_nothing_comes_back_within_the_band_and_all_of_it_at_the_cap():
    """Within the band (61-66 N, where the bleed acts, and under it) the push stays where the bleed left it; a force
    over the band with the cap in charge still gives it back."""
    law = _law()
    _bleed(law)
    for k, Fn in enumerate((65.9, 62.0, 58.0, 55.0)):
        assert _cycle(law, Fn, 0.15 + k * DT)[0] == pytest.approx(1.0, rel=1e-9)
    assert _cycle(law, 70.0, 0.2, engaged=1.0)[0] == pytest.approx(3.0, rel=1e-9)


@pytest.mark.parametrize("how", ["after the window", "a pit", "the retract"])
def test_it_is_dropped_after_the_window_at_a_pit_and_at_the_retract(how):
    """After 0.25 s (the integral would have let the push go on its own), the force falling to under the nominal by
    the band's top (53.9 N: a pit, contact lost, the air between passes) or the retract (the integral reset) drop
    what was kept aside for good: a feature after it gets nothing back."""
    law = _law()
    _bleed(law)
    if how == "after the window":
        assert _cycle(law, 60.0, 0.2501)[0] == pytest.approx(1.0, rel=1e-9)
    elif how == "a pit":
        assert _cycle(law, 53.9, 0.15)[0] == pytest.approx(1.0, rel=1e-9)
    else:
        law._retract = object()
        assert _cycle(law, 60.0, 0.15)[0] == 0.0
        law._retract = None
        _cycle(law, 60.0, 0.16, push_N=1.0)
    assert law._bled_aside == 0.0
    assert _cycle(law, 70.0, 0.2)[0] == pytest.approx(1.0, rel=1e-9)


def test_without_the_bleed_the_key_does_nothing():
    law = _law(*NO_HANDOVER_BLEED)
    assert law.bleed_per_s is None
    assert _bleed(law) == pytest.approx(3.0, rel=1e-12)
    assert _cycle(law, 70.0, 0.15)[0] == pytest.approx(3.0, rel=1e-12)


@pytest.mark.parametrize("value", ["0", "-0.1", "11", "a"])
def test_bad_values_exit_2_naming_the_key(value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"{RESTORE}={value}"]) == 2
    assert RESTORE in capsys.readouterr().err


def test_the_step_keeps_the_bleeds_nominal_and_the_1mm_lump_its_cap():
    """The targets table's cases (industrial, 1 kHz, one cycle of delay). The first 10 mm are the same run in every
    case; the step's nominal window is that flat up to 1 mm before its edge, the lump's flank starts at 10 mm.
    With the bleed and the restore the step reads 60.8 N as with the bleed alone (63.3 N without either); the 1 mm
    lump meets its flank with the push given back (>= 2 N at 11-17 mm; 0.94 N with the bleed alone) and its cap's
    median over 12-16 mm is back over 124 N (109-119 N with the bleed alone), its removal not under main's 0.824."""
    _, res, _ = run("sharp step 0.6 mm", "industrial")
    assert 60.0 < res.metrics["fn_nominal_settled_N"] < 62.0
    lump = {}
    for name, keys in (("bleed", BLEED_ALONE), ("shipped", []), ("neither", NO_HANDOVER_BLEED)):
        cfg, res, law = run("lump 1 mm", "industrial", keys)
        lump[name] = (res.metrics, {r["s_mm"]: r for r in table(cfg, res, law)})
    cap = {k: [v[1][float(s)]["Fn_N"] for s in range(12, 17)] for k, v in lump.items()}
    assert max(cap["bleed"]) < 119.0 and min(cap["shipped"]) > 124.0
    assert all(lump["shipped"][1][float(s)]["integral_N"] > 2.0 for s in range(11, 18))
    assert all(lump["bleed"][1][float(s)]["integral_N"] < 1.0 for s in range(11, 18))
    removed = {k: v[0]["feature_removed_vs_allowed"] for k, v in lump.items()}
    assert removed["bleed"] < 0.75 < removed["neither"] <= removed["shipped"]
    assert lump["shipped"][0]["fn_max_N"] <= 1.03 * cfg.control.F_nmax_N


def test_a_lump_met_a_second_after_the_hand_over_gets_nothing_back():
    """A 1 mm lump at 30 mm of a 45 mm part (the industrial configuration, one pass): its flank comes ~1 s after the
    hand-over, when the integral would long have let the touch-off's push go. Given back there (no window) the push
    is one that lump never had, and it peaks at 161.6 N (1.078 F_nmax; 147.6 N without the bleed); with the window it
    runs as with the bleed alone (144.8 N)."""
    late = ["scenario.passes=1", "workpiece.length_mm=45",
            "workpiece.features=[{kind: lump, center_mm: 30.0, height_mm: 1.0, width_mm: 10.0, edge_mm: 3.0}]"]

    def peak(*ov):
        return simulate(load_config(CONFIGS / INDUSTRIAL, [*late, *ov])).metrics["fn_max_N"]

    shipped, alone, no_window = peak(), peak(*BLEED_ALONE), peak(f"{RESTORE}=10")
    assert shipped == pytest.approx(alone, rel=1e-9)
    assert shipped <= 1.0 * 150.0 and no_window > 1.03 * 150.0
