"""The wrist F/T sensor chain, per axis (x, y), at the sensor's own sample rate:

    true force + bias + drift t  ->  sample-and-hold  ->  low-pass (1st order, or 2nd-order Butterworth)
    ->  + white noise  ->  quantisation (N per LSB)  ->  saturation (+-range)  ->  transport latency

A sample is taken at the end of every `every`-th physics sub-step (the force evaluated in it), so with the
sensor at the control rate the sample of control instant k is the force of the sub-step just before it,
as the ideal plant reports it. The latency is a ring buffer at the physics rate: the report at sub-step j
is the held sample of sub-step j - delay, exactly. The noise is drawn outside the kernel (a numpy
Generator seeded by plant.sensor.seed, in blocks) so the Python and compiled kernels see the same numbers.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field

from hil_core.config import ConfigError
from hil_core.plant_elements import register
from protocol.registry import Section

# parameters
EVERY, DELAY, ORDER, B0, B1, B2, A1, A2, NOISE, LSB, RANGE, BIAS_X, BIAS_Y, DRIFT_X, DRIFT_Y = range(15)
N_PARAMS = 15
# state: filter (two per axis, transposed direct form II), the held sample, the report, ring index, noise index
ZX1, ZX2, ZY1, ZY2, HELD_X, HELD_Y, OUT_X, OUT_Y, RING_I, NOISE_I = range(10)
RING = 10  # the ring buffer: 2 x delay floats from here


def filter_coefficients(order: int, fc_hz: float | None, fs_hz: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of y = b0 x + b1 x' + b2 x'' - a1 y' - a2 y'' (primes: earlier samples)."""
    if fc_hz is None:
        return 1.0, 0.0, 0.0, 0.0, 0.0
    if order == 1:
        alpha = 1.0 - math.exp(-2.0 * math.pi * fc_hz / fs_hz)  # exponential smoothing, as the ideal plant had
        return alpha, 0.0, 0.0, alpha - 1.0, 0.0
    # 2nd-order Butterworth by the bilinear transform, pre-warped so that |H| = 1/sqrt(2) at fc exactly
    K = math.tan(math.pi * fc_hz / fs_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * K + K * K)
    b0 = K * K * norm
    return b0, 2.0 * b0, b0, 2.0 * (K * K - 1.0) * norm, (1.0 - math.sqrt(2.0) * K + K * K) * norm


def params(s, physics_rate_hz: float, control_period_s: float) -> list[float]:
    """From plant.sensor (SensorConfig, below)."""
    fs = s.sample_rate_hz if s.sample_rate_hz is not None else 1.0 / control_period_s
    every = round(physics_rate_hz / fs)
    delay = round(s.latency_s * physics_rate_hz)
    b0, b1, b2, a1, a2 = filter_coefficients(s.lowpass_order, s.lowpass_hz, fs)
    order = 0 if s.lowpass_hz is None else s.lowpass_order
    rng = math.inf if s.range_N is None else s.range_N
    return [float(every), float(delay), float(order), b0, b1, b2, a1, a2, s.noise_std_N, s.lsb_N, rng,
            s.bias_N[0], s.bias_N[1], s.bias_drift_N_per_s[0], s.bias_drift_N_per_s[1]]


def samples_per_period(p, substeps: int) -> int:
    """At most this many samples in one control period (the noise the kernel may draw: 2 per sample)."""
    return substeps // int(p[EVERY]) + 1


def _shape(p, v: float, noise: float) -> float:
    """Noise, quantisation, saturation of one filtered value."""
    v += p[NOISE] * noise
    lsb = p[LSB]
    if lsb > 0.0:
        v = lsb * math.floor(v / lsb + 0.5)
    r = p[RANGE]
    if v > r:
        v = r
    elif v < -r:
        v = -r
    return v


def initial_state(p, fx: float, fy: float) -> list[float]:
    """The chain at rest on a constant force (fx, fy): the filter in steady state, the ring full of it."""
    ux, uy = fx + p[BIAS_X], fy + p[BIAS_Y]
    b0, b2, a2 = p[B0], p[B2], p[A2]
    hx, hy = _shape(p, ux, 0.0), _shape(p, uy, 0.0)
    # transposed direct form II at DC (gain 1): y = u, z1 = u (1 - b0), z2 = u (b2 - a2)
    s = [ux * (1.0 - b0), ux * (b2 - a2), uy * (1.0 - b0), uy * (b2 - a2), hx, hy, hx, hy, 0.0, 0.0]
    s += [hx, hy] * int(p[DELAY])
    return s


def sensor_substep(p, s, noise, fx: float, fy: float, k: int, dt: float) -> None:
    """After sub-step k (its force (fx, fy)): a sample when one is due, then one physics step of latency."""
    if (k + 1) % int(p[EVERY]) == 0:
        t = (k + 1) * dt
        ux = fx + p[BIAS_X] + p[DRIFT_X] * t
        uy = fy + p[BIAS_Y] + p[DRIFT_Y] * t
        b0, b1, b2, a1, a2 = p[B0], p[B1], p[B2], p[A1], p[A2]
        yx = b0 * ux + s[ZX1]
        s[ZX1] = b1 * ux - a1 * yx + s[ZX2]
        s[ZX2] = b2 * ux - a2 * yx
        yy = b0 * uy + s[ZY1]
        s[ZY1] = b1 * uy - a1 * yy + s[ZY2]
        s[ZY2] = b2 * uy - a2 * yy
        nx = ny = 0.0
        if p[NOISE] > 0.0:
            i = int(s[NOISE_I])
            nx, ny = noise[i], noise[i + 1]
            s[NOISE_I] = i + 2
        s[HELD_X] = _shape(p, yx, nx)
        s[HELD_Y] = _shape(p, yy, ny)
    d = int(p[DELAY])
    if d == 0:
        s[OUT_X], s[OUT_Y] = s[HELD_X], s[HELD_Y]
    else:
        j = RING + 2 * int(s[RING_I])
        s[OUT_X], s[OUT_Y] = s[j], s[j + 1]
        s[j], s[j + 1] = s[HELD_X], s[HELD_Y]
        s[RING_I] = (int(s[RING_I]) + 1) % d


# ---- the element's declaration: its config section (plant.sensor) and its registration ----------------------

Pair2 = tuple[Annotated[float, Field(ge=-1e4, le=1e4)], Annotated[float, Field(ge=-1e4, le=1e4)]]


class SensorConfig(Section):
    """plant.sensor: the wrist F/T sensor chain (plant_emulator/elements/sensor.py). Per axis, in order:
    bias + drift, sample-and-hold at the sensor's rate, low-pass, white noise, quantisation, saturation,
    transport latency. All defaults: the true contact force at each control sample (the ideal sensor)."""

    sample_rate_hz: float | None = Field(None, gt=0.0, le=1e6, description="Hz, the sensor's own sample rate "
                                         "(sample-and-hold); null = the control rate. Must divide "
                                         "plant.physics_rate_hz")
    latency_s: float = Field(0.0, ge=0.0, le=0.1, description="s, transport latency from a sample to its report; "
                             "a whole number of physics sub-steps")
    bias_N: Pair2 = Field((0.0, 0.0), description="N, (x, y) offset of the reading at the start of the run")
    bias_drift_N_per_s: tuple[Annotated[float, Field(ge=-100.0, le=100.0)],
                              Annotated[float, Field(ge=-100.0, le=100.0)]] = Field(
        (0.0, 0.0), description="N/s, (x, y) linear drift of the bias over the run")
    lowpass_hz: float | None = Field(None, gt=0.0, le=1e6, description="Hz, the sensor's low-pass cut-off at its "
                                     "sample rate; null: none")
    lowpass_order: Literal[1, 2] = Field(1, description="1: first-order (exponential smoothing); 2: 2nd-order "
                                         "Butterworth (bilinear, pre-warped: -3 dB at lowpass_hz)")
    noise_std_N: float = Field(0.0, ge=0.0, le=1000.0, description="N rms, white noise on each sample and axis "
                               "(after the filter: the figure a datasheet gives)")
    lsb_N: float = Field(0.0, ge=0.0, le=100.0, description="N per LSB, quantisation of the reading; 0: none")
    range_N: float | None = Field(None, gt=0.0, le=1e6, description="N, saturation of each axis at +-range_N; "
                                  "null: none")
    seed: int = Field(0, ge=0, description="seed of the noise")

    @property
    def active(self) -> bool:
        return (self.sample_rate_hz is not None or self.latency_s > 0.0 or any(self.bias_N)
                or any(self.bias_drift_N_per_s) or self.lowpass_hz is not None or self.noise_std_N > 0.0
                or self.lsb_N > 0.0 or self.range_N is not None)


def check(cfg) -> None:
    """Rates that divide, a latency of whole sub-steps, a filter below Nyquist."""
    pl = cfg.plant
    dt = 1.0 / pl.physics_rate_hz
    sen = pl.sensor
    fs = sen.sample_rate_hz if sen.sample_rate_hz is not None else 1.0 / cfg.control.period_s
    every = pl.physics_rate_hz / fs
    if abs(every - round(every)) > 1e-6 or round(every) < 1:
        raise ConfigError("plant.sensor.sample_rate_hz", f"must divide plant.physics_rate_hz {pl.physics_rate_hz:g} Hz "
                          f"(got {fs:g} Hz)")
    lat = sen.latency_s / dt
    if abs(lat - round(lat)) > 1e-6:
        raise ConfigError("plant.sensor.latency_s", f"must be a whole number of physics sub-steps ({dt * 1e6:g} us), "
                          f"got {sen.latency_s:g} s")
    if sen.lowpass_hz is not None and sen.lowpass_hz >= 0.5 * fs:
        raise ConfigError("plant.sensor.lowpass_hz", f"must be below half the sensor's sample rate ({0.5 * fs:g} Hz)")


register("sensor", section=SensorConfig, enabled=lambda s: s.active, check=check,
         description="the wrist F/T sensor chain: sample-and-hold, bias + drift, low-pass, noise, LSB, range, latency",
         params=lambda sec, cfg, timeline: params(sec, cfg.plant.physics_rate_hz, cfg.control.period_s),
         n_params=N_PARAMS, initial_state=lambda p, start: initial_state(p, start.fx, start.fy), data_slot="ss",
         kernel_order=2)
