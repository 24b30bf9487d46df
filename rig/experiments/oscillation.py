"""Offline detector of the self-induced oscillation of the landing loop, on a recorded divergence.

Input: a landing segment, times t (s), height h (m) and the divergence w_z = -h'/h (1/s, eq 23),
e.g. the ground truth from rig/vehicle/odom and rig/deck/odom (`landing_signals`). Without w_z it is
taken from the height, w_z = -d ln h / dt. The algorithm:

1. Resample to a uniform grid (median sample interval) and remove the slow part of w_z: subtract a
   centred moving average of `trend_window` s. This high-pass keeps the oscillation (the delay
   margin puts it near 1 / (4 tau) >= 1 Hz for tau <= 0.25 s, docs/theory.md T6) and removes the
   set-point omega*, the exponential descent and slow deck motion (gain 1 - sinc(f W): 0.14 at
   0.2 Hz, >= 0.79 above 1 / W).
2. Envelope: the centred RMS over `envelope_window` s of the residual scaled by
   (h / h_start)^height_exponent. A stable loop driven by white flow noise has a w_z fluctuation
   growing as 1 / sqrt(h) while h falls (its bandwidth k / h grows, docs/theory.md T11); the default
   exponent 1/2 divides that out, so that the envelope rises only where the loop loses its margin.
3. Noise floor: the median of the envelope over the reference interval `reference` (s after the
   start of the segment: after the hover -> landing transient, well above any onset; the height
   there must be above the onset height for the detection to mean anything).
4. Onset: the first time the envelope rises above `factor` x noise floor and stays above for
   `hold` s (or to the end of the segment). The onset height is the moving-average height there.
   With noise on (the oracle or vision noise) the floor is the loop's response to that noise; on a
   noise-free run the floor is round-off and the threshold is reached late (docs/theory.md).
5. Frequency: the spectral peak (Hann window, zero-padded FFT, above `min_hz`) of the residual over
   `frequency_window` s from the onset; the zero-crossing rate over the same window is also given.

Because the amplitude needs time to grow from the floor to the threshold while h keeps decreasing,
the detected height lies below the delay-margin height h* (about 0.7-0.9 h* for omega* = 0.1 1/s
and factor 8, docs/theory.md T10). A factor well above the floor's own fluctuations (about x3 for a
1.5 s window) makes the crossing fall in the exponential growth, where its timing hardly depends on
the noise realisation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.topics import CONTROLLER_STATUS, DECK_ODOM, VEHICLE_CONTACT, VEHICLE_ODOM


@dataclass(frozen=True)
class DetectorSettings:
    trend_window: float = 1.0  # (s) centred moving average removed from w_z
    envelope_window: float = 1.5  # (s) centred RMS window
    reference: tuple[float, float] = (2.0, 5.0)  # (s after the segment start) noise-floor interval
    factor: float = 8.0  # threshold = factor x noise floor
    hold: float = 1.0  # (s) the envelope stays above the threshold this long
    frequency_window: float = 2.0  # (s) from the onset, for the frequency
    min_hz: float = 0.5  # (Hz) lowest frequency of the spectral peak search
    height_exponent: float = 0.5  # residual scaled by (h / h_start)^this before the envelope (step 2)


@dataclass(frozen=True)
class Onset:
    detected: bool
    time: float | None  # (s) onset time
    height: float | None  # (m) smoothed h at the onset
    frequency_hz: float | None  # (Hz) spectral peak after the onset
    zero_crossing_hz: float | None  # (Hz) half the zero-crossing rate after the onset
    noise_floor: float  # (1/s) median envelope over the reference interval
    threshold: float  # (1/s) factor x noise floor
    peak_envelope: float  # (1/s) maximum of the envelope over the segment
    t: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # uniform grid (s)
    envelope: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # (1/s)
    residual: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # (1/s)

    def as_dict(self) -> dict[str, Any]:
        return {"detected": self.detected, "time_s": self.time, "height_m": self.height,
                "frequency_hz": self.frequency_hz, "zero_crossing_hz": self.zero_crossing_hz,
                "noise_floor": self.noise_floor, "threshold": self.threshold,
                "peak_envelope": self.peak_envelope}


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over n samples; shorter (normalised) windows at the ends."""
    n = max(1, int(n))
    c = np.concatenate([[0.0], np.cumsum(x, dtype=float)])
    i = np.arange(len(x))
    lo = np.clip(i - n // 2, 0, len(x))
    hi = np.clip(i - n // 2 + n, 0, len(x))
    return (c[hi] - c[lo]) / np.maximum(hi - lo, 1)


def divergence_from_height(t: np.ndarray, h: np.ndarray) -> np.ndarray:
    """w_z = -d ln h / dt (eq 23) by central differences."""
    return -np.gradient(np.log(np.maximum(h, 1e-9)), t)


def detect_onset(t: np.ndarray, h: np.ndarray, w: np.ndarray | None = None,
                 settings: DetectorSettings | None = None) -> Onset:
    """Run the detector of the module doc on one landing segment."""
    s = settings or DetectorSettings()
    t = np.asarray(t, dtype=float)
    h = np.asarray(h, dtype=float)
    if len(t) < 16:
        raise ValueError(f"segment too short: {len(t)} samples")
    dt = float(np.median(np.diff(t)))
    if not dt > 0.0:
        raise ValueError("times must increase")
    tu = np.arange(t[0], t[-1] + 0.5 * dt, dt)
    hu = np.interp(tu, t, h)
    wu = np.interp(tu, t, w) if w is not None else divergence_from_height(tu, hu)
    n_trend = max(3, round(s.trend_window / dt))
    resid = wu - moving_average(wu, n_trend)  # step 1
    h_smooth = moving_average(hu, n_trend)
    scaled = resid * (np.maximum(h_smooth, 1e-9) / h_smooth[0]) ** s.height_exponent
    env = np.sqrt(moving_average(scaled * scaled, max(3, round(s.envelope_window / dt))))  # step 2
    rel = tu - tu[0]
    ref = (rel >= s.reference[0]) & (rel <= s.reference[1])
    if not ref.any():
        raise ValueError(f"segment of {rel[-1]:.2f} s does not cover the reference interval {s.reference}")
    floor = float(np.median(env[ref]))  # step 3
    thr = s.factor * floor
    above = (env > thr) & (rel >= s.reference[0])
    n_hold = max(1, round(s.hold / dt))
    i_on = _first_sustained(above, n_hold)  # step 4
    peak = float(env[rel >= s.reference[0]].max())
    if i_on is None:
        return Onset(False, None, None, None, None, floor, thr, peak, tu, env, resid)
    t_on = float(tu[i_on])
    seg = (tu >= t_on) & (tu <= t_on + s.frequency_window)  # step 5
    f_peak, f_zc = _frequency(resid[seg], dt, s.min_hz)
    return Onset(True, t_on, float(h_smooth[i_on]), f_peak, f_zc, floor, thr, peak, tu, env, resid)


def _first_sustained(above: np.ndarray, n_hold: int) -> int | None:
    """First index from which `above` holds for n_hold samples, or to the end of the array."""
    n = len(above)
    i = 0
    while i < n:
        if not above[i]:
            i += 1
            continue
        j = i
        while j < n and above[j]:
            j += 1
        if j - i >= n_hold or (j == n and j - i >= max(1, n_hold // 2)):
            return i
        i = j
    return None


def _frequency(x: np.ndarray, dt: float, min_hz: float) -> tuple[float | None, float | None]:
    if len(x) < 8:
        return None, None
    x = x - x.mean()
    n_fft = 1 << max(12, math.ceil(math.log2(len(x) * 16)))
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)), n_fft))
    f = np.fft.rfftfreq(n_fft, dt)
    band = f >= min_hz
    if not band.any() or not np.any(spec[band] > 0):
        return None, None
    f_peak = float(f[band][int(np.argmax(spec[band]))])
    crossings = np.count_nonzero(np.signbit(x[1:]) != np.signbit(x[:-1]))
    f_zc = crossings / (2.0 * dt * (len(x) - 1))
    return f_peak, float(f_zc)


# -- recordings ------------------------------------------------------------------------------------------


@dataclass
class LandingSignals:
    t: np.ndarray  # (s) vehicle odom stamps within the landing phase, before touchdown
    h: np.ndarray  # (m) h = z_G - z
    w: np.ndarray  # (1/s) true divergence -h'/h
    w_measured_t: np.ndarray  # (s) controller status stamps
    w_measured: np.ndarray  # (1/s) w_z the controller used
    start: float  # (s) start of the landing phase
    end: float  # (s) end of the segment (touchdown, phase change or end of run)


SIGNAL_TOPICS = (CONTROLLER_STATUS, VEHICLE_CONTACT, VEHICLE_ODOM, DECK_ODOM)  # what landing_signals reads


def landing_signals(rec: Path | Mapping[str, list[Any]], min_height: float = 0.0) -> LandingSignals | None:
    """The landing segment of a recording (or of its SIGNAL_TOPICS' messages, already read): true h and
    w_z from odom (and the w_z the controller used).

    The segment ends at the first contact, at the end of the landing phase, or at the first sample
    with h <= min_height; None when the run has no landing phase.
    """
    from rig.record.analysis import height_series, messages_of, odom_series, stamp_s
    from rig.record.summary import landing_window

    got = messages_of(rec, SIGNAL_TOPICS) if isinstance(rec, Path) else rec
    status = got[CONTROLLER_STATUS]
    win = landing_window(status) if status else None
    if win is None:
        return None
    t0, t1 = win
    contact = [stamp_s(c) for c in got[VEHICLE_CONTACT] if c.in_contact]
    if contact and contact[0] > t0:
        t1 = min(t1, contact[0])
    vehicle, deck = got[VEHICLE_ODOM], got[DECK_ODOM]
    hs = height_series(vehicle, deck)
    vs, ds = odom_series(vehicle), odom_series(deck)
    hdot = np.interp(vs.t, ds.t, ds.values[:, 5]) - vs.values[:, 5]  # h' = z_G' - z'
    hv = hs.values[:, 0]
    sel = (hs.t >= t0) & (hs.t <= t1)
    low = np.nonzero(sel & (hv <= min_height))[0]
    if len(low):
        sel &= hs.t < hs.t[low[0]]
    ts = np.array([stamp_s(x) for x in status])
    wm = np.array([x.w_measured.z for x in status])
    ms = (ts >= t0) & (ts <= t1)
    return LandingSignals(hs.t[sel], hv[sel], -hdot[sel] / np.maximum(hv[sel], 1e-9), ts[ms], wm[ms], t0,
                          float(hs.t[sel][-1]) if sel.any() else t1)


def detect_in_recording(rec: Path | Mapping[str, list[Any]], settings: DetectorSettings | None = None,
                        min_height: float = 0.0) -> tuple[Onset | None, LandingSignals | None]:
    """detect_onset on the true divergence of the landing segment of a recording."""
    sig = landing_signals(rec, min_height)
    if sig is None or len(sig.t) < 16:
        return None, sig
    return detect_onset(sig.t, sig.h, sig.w, settings), sig
