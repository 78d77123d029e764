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
    """From plant.sensor (hil_core.config.SensorConfig)."""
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
