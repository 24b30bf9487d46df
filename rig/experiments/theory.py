"""Delay-margin prediction of the self-induced oscillation of the landing law (eq 25); derivation in
docs/theory.md.

Linearising eq 29 around the exponential descent, with the flow seen by the controller delayed by a
total tau, the velocity perturbation v = delta h' obeys (frozen height h, docs/theory.md eq T4)

    v'(t) = -(k / h) v(t - tau)                                                        (T4)

which is stable while k tau / h < pi / 2. With a fixed gain the loop therefore oscillates below

    h* = 2 k tau / pi                                                                  (T5)

at the angular frequency pi / (2 tau), i.e. f* = 1 / (4 tau) Hz (T6). The total delay is

    tau = L + T / 2 + T_frame / 2                                                      (T7)

L the transport latency of the flow (link latency), T = 1 / rate_hz the controller period (its
sample-and-hold adds T / 2), T_frame = 1 / frame_hz the frame interval of a flow measurement that is
an average over the interval between two frames (vision: centred T_frame / 2 before its stamp); the
oracle flow is an instantaneous sample at its stamp, so it has no frame term (frame_hz = None).

`discrete_onset_height` is the exact sampled-data counterpart for an age L of the flow sample used at
each controller step (T8-T9), without the T / 2 approximation.
"""

from __future__ import annotations

import math

import numpy as np


def total_delay(latency_s: float, rate_hz: float, frame_hz: float | None = None) -> float:
    """tau of T7 (s): latency + controller sample-and-hold T/2 + flow frame interval T_frame/2."""
    if not (latency_s >= 0.0 and rate_hz > 0.0):
        raise ValueError(f"latency must be >= 0 and rate > 0, got {latency_s}, {rate_hz}")
    tau = latency_s + 0.5 / rate_hz  # T7: sample-and-hold at period T adds T/2
    if frame_hz:
        tau += 0.5 / frame_hz  # T7: flow averaged over the frame interval
    return tau


def predicted_onset_height(k: float, latency_s: float, rate_hz: float, frame_hz: float | None = None) -> float:
    """h* = 2 k tau / pi (m), T5: below this height the loop of eq 25 with gain k (1/s) oscillates."""
    if not k > 0.0:
        raise ValueError(f"k must be positive, got {k}")
    return 2.0 * k * total_delay(latency_s, rate_hz, frame_hz) / math.pi  # T5


def predicted_oscillation_hz(latency_s: float, rate_hz: float, frame_hz: float | None = None) -> float:
    """f* = 1 / (4 tau) (Hz), T6: the frequency of the oscillation at its onset (independent of k)."""
    return 1.0 / (4.0 * total_delay(latency_s, rate_hz, frame_hz))  # T6


def critical_loop_gain(age_s: float, rate_hz: float) -> tuple[float, float]:
    """Exact sampled-data limit (T8-T9): the loop gain g* = k T / h at which the discrete loop

        v_{j+1} = v_j - g ((1 - f) v_{j-n} + f v_{j-n-1}),   age = (n + f) T, 0 <= f < 1      (T8)

    (integrator plant, sample-and-hold command at period T, flow sample of age `age_s` linearly
    interpolated from the exact velocity samples) reaches the unit circle, and the frequency (Hz) of
    the critical root. For f = 0: g* = 2 sin(pi / (2 (2 n + 1))), f = 1 / (2 (2 n + 1) T).   (T9)
    Returns (g*, f_hz).
    """
    if not (age_s >= 0.0 and rate_hz > 0.0):
        raise ValueError(f"age must be >= 0 and rate > 0, got {age_s}, {rate_hz}")
    period = 1.0 / rate_hz
    x = age_s / period
    n = math.floor(x + 1e-9)
    f = max(0.0, x - n)
    if f < 1e-9:
        g = 2.0 * math.sin(math.pi / (2.0 * (2 * n + 1)))  # T9
        return g, 1.0 / (2.0 * (2 * n + 1) * period)

    def radius(g: float) -> tuple[float, complex]:
        # z^{n+2} - z^{n+1} + g (1 - f) z + g f = 0  (T8 in z)
        coeffs = np.zeros(n + 3)
        coeffs[0], coeffs[1] = 1.0, -1.0
        coeffs[-2] += g * (1.0 - f)
        coeffs[-1] += g * f
        roots = np.roots(coeffs)
        i = int(np.argmax(np.abs(roots)))
        return float(abs(roots[i])), complex(roots[i])

    lo, hi = 1e-6, 2.0
    while radius(hi)[0] < 1.0:  # g* <= 4 (at f = 1/4, n = 0); grow the bracket until unstable
        lo, hi = hi, 2.0 * hi
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if radius(mid)[0] < 1.0:
            lo = mid
        else:
            hi = mid
    z = radius(hi)[1]
    return lo, abs(math.atan2(z.imag, z.real)) / (2.0 * math.pi * period)


def discrete_onset_height(k: float, age_s: float, rate_hz: float) -> float:
    """h* = k T / g* (m) of the exact sampled loop (T8-T9) for a flow sample of age `age_s`."""
    g, _ = critical_loop_gain(age_s, rate_hz)
    return k / (rate_hz * g)


def discrete_oscillation_hz(age_s: float, rate_hz: float) -> float:
    """Frequency (Hz) of the critical root of the exact sampled loop (T8-T9)."""
    return critical_loop_gain(age_s, rate_hz)[1]


def low_height_decay_rate(alpha: float, k: float, h: float, order: int = 1) -> float:
    """Local decay rate beta = -h'/h at height h of the delay-free eq 29 with constant alpha, once the
    start transient has died out (T3): the quasi-steady series in alpha h / k,

        beta = alpha (1 + alpha h / k + 3 (alpha h / k)^2 + ...)                           (T3)

    order 1 (default) keeps the first correction, order 2 the second as well."""
    x = alpha * h / k
    if order == 1:
        return alpha * (1.0 + x)  # T3
    if order == 2:
        return alpha * (1.0 + x + 3.0 * x * x)  # T3
    raise ValueError(f"order must be 1 or 2, got {order}")
