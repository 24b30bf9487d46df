"""The wind-gust force (world NED, newtons): a 1-cosine discrete gust, optionally with Dryden turbulence.

one_minus_cosine: F(t) = F (1 - cos(pi (t - start) / T)) / 2 for start <= t < start + T, then F held, 0
before start. The force ends up constant, as Theorem 3.1 assumes of Delta.

dryden: the same mean gust plus turbulence from start on: white noise through the Dryden forms
(MIL-F-8785C) with time constant tau = length_scale / airspeed, the x axis (taken as the mean wind's)
through the longitudinal form 1 / (1 + tau s), y and z through the lateral/vertical form
(1 + sqrt(3) tau s) / (1 + tau s)^2, each scaled so its stationary standard deviation is `intensity`
(N). The noise is held over each sample period 1 / rate_hz and the filters are discretised exactly on
that grid (linear interpolation in between), so sample k depends only on the seed and k.
"""

from __future__ import annotations

import math
import random
from array import array
from dataclasses import dataclass
from typing import Literal

from protocol.schema_fields import schema_field

Vec3 = tuple[float, float, float]
MODES = ("one_minus_cosine", "dryden")
_SQRT3 = math.sqrt(3.0)


@dataclass(frozen=True)
class GustParams:
    # Schema fields (wind_gust.*, rig/config_schema.py; defaults equal the schema's).
    mode: Literal["one_minus_cosine", "dryden"] = schema_field("wind_gust", "one_minus_cosine")
    force: Vec3 = schema_field("wind_gust", (0.5, 0.0, 0.0))  # N, world NED, held after the rise
    start: float = schema_field("wind_gust", 1.0)  # s, sim time the rise begins
    rise_time: float = schema_field("wind_gust", 1.0)  # s, T of the 1-cosine
    intensity: float = schema_field("wind_gust", 0.2)  # N, Dryden stationary std per axis
    length_scale: float = schema_field("wind_gust", 10.0)  # m, Dryden L
    airspeed: float = schema_field("wind_gust", 5.0)  # m/s, Dryden V (tau = L / V)
    rate_hz: float = schema_field("wind_gust", 50.0)  # Hz, publication rate = Dryden sample rate
    # Run-time field (the node derives it from run.seed).
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "force", tuple(float(f) for f in self.force))
        if self.mode not in MODES:
            raise ValueError(f"unknown wind_gust mode {self.mode!r} (expected one of {', '.join(MODES)})")
        if len(self.force) != 3 or not all(math.isfinite(f) for f in self.force):
            raise ValueError("force must be a finite 3-vector")
        for name in ("rise_time", "length_scale", "airspeed", "rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not (math.isfinite(self.start) and self.start >= 0.0):
            raise ValueError(f"start must be finite and >= 0, got {self.start!r}")
        if not (math.isfinite(self.intensity) and self.intensity >= 0.0):
            raise ValueError(f"intensity must be finite and >= 0, got {self.intensity!r}")

    @property
    def tau(self) -> float:
        """(s) Dryden time constant L / V."""
        return self.length_scale / self.airspeed

    @property
    def period(self) -> float:
        """(s) 1 / rate_hz: the publication period and the Dryden sample period."""
        return 1.0 / self.rate_hz


def one_minus_cosine(t: float, start: float, rise_time: float) -> float:
    """The 1-cosine shape in [0, 1]: 0 before start, (1 - cos(pi s / T)) / 2 over the rise, then 1."""
    s = t - start
    if s <= 0.0:
        return 0.0
    if s >= rise_time:
        return 1.0
    return 0.5 * (1.0 - math.cos(math.pi * s / rise_time))


class _SecondOrder:
    """Exact discretisation of x1' = (n - x1) / tau, x2' = (x1 - x2) / tau with n held over dt, and the
    output y = x2 + sqrt(3) tau x2' = sqrt(3) x1 + (1 - sqrt(3)) x2, scaled to stationary std 1."""

    def __init__(self, tau: float, dt: float) -> None:
        a = math.exp(-dt / tau)
        c = a * dt / tau
        self.a, self.c = a, c
        self.g1, self.g2 = 1.0 - a, 1.0 - a - c  # Gamma = integral of exp(M s) B over the step
        # Stationary covariance P = Phi P Phi^T + Gamma Gamma^T, Phi = [[a, 0], [c, a]] (closed form).
        k = 1.0 - a * a
        p11 = self.g1 * self.g1 / k
        p12 = (self.g1 * self.g2 + a * c * p11) / k
        p22 = (self.g2 * self.g2 + c * c * p11 + 2.0 * a * c * p12) / k
        var = 3.0 * p11 + 2.0 * _SQRT3 * (1.0 - _SQRT3) * p12 + (1.0 - _SQRT3) ** 2 * p22
        self.scale = 1.0 / math.sqrt(var)
        l11 = math.sqrt(p11)
        l21 = p12 / l11
        self.chol = (l11, l21, math.sqrt(max(p22 - l21 * l21, 0.0)))

    def start(self, z1: float, z2: float) -> tuple[float, float]:
        """A state drawn from the stationary distribution (z1, z2 standard normal)."""
        l11, l21, l22 = self.chol
        return (l11 * z1, l21 * z1 + l22 * z2)

    def step(self, x: tuple[float, float], n: float) -> tuple[float, float]:
        x1, x2 = x
        return (self.a * x1 + self.g1 * n, self.c * x1 + self.a * x2 + self.g2 * n)

    def output(self, x: tuple[float, float]) -> float:
        return self.scale * (_SQRT3 * x[0] + (1.0 - _SQRT3) * x[1])


class Gust:
    """The gust force at sim time t (any order of queries): at(t) = mean(t) + turbulence(t)."""

    def __init__(self, params: GustParams | None = None) -> None:
        self.params = p = params or GustParams()
        self._dryden = p.mode == "dryden" and p.intensity > 0.0
        self._dt = p.period
        self._a = math.exp(-p.period / p.tau)
        self._b = math.sqrt(1.0 - self._a * self._a)
        self._lateral = _SecondOrder(p.tau, p.period)
        self._rng = random.Random(f"wind-gust/{p.seed}")
        self._samples: tuple[array, array, array] = (array("d"), array("d"), array("d"))
        self._x = 0.0
        self._y = (0.0, 0.0)
        self._z = (0.0, 0.0)

    def mean(self, t: float) -> Vec3:
        """The 1-cosine gust alone."""
        p = self.params
        r = one_minus_cosine(t, p.start, p.rise_time)
        return (r * p.force[0], r * p.force[1], r * p.force[2])

    def turbulence(self, t: float) -> Vec3:
        """The Dryden part (zero before start and in one_minus_cosine mode)."""
        s = (t - self.params.start) / self._dt
        if not self._dryden or s < 0.0:
            return (0.0, 0.0, 0.0)
        k = int(s)
        f = s - k
        self._extend(k + 1)
        gx, gy, gz = self._samples
        f0 = 1.0 - f
        return (f0 * gx[k] + f * gx[k + 1], f0 * gy[k] + f * gy[k + 1], f0 * gz[k] + f * gz[k + 1])

    def at(self, t: float) -> Vec3:
        mx, my, mz = self.mean(t)
        if not self._dryden:
            return (mx, my, mz)
        tx, ty, tz = self.turbulence(t)
        return (mx + tx, my + ty, mz + tz)

    def _extend(self, k: int) -> None:
        gx, gy, gz = self._samples
        sigma = self.params.intensity
        gauss = self._rng.gauss
        lat = self._lateral
        if not gx:
            # Start from the stationary distribution: the statistics do not depend on t.
            self._x = gauss(0.0, 1.0)
            self._y = lat.start(gauss(0.0, 1.0), gauss(0.0, 1.0))
            self._z = lat.start(gauss(0.0, 1.0), gauss(0.0, 1.0))
            gx.append(sigma * self._x)
            gy.append(sigma * lat.output(self._y))
            gz.append(sigma * lat.output(self._z))
        a, b = self._a, self._b
        while len(gx) <= k:
            self._x = a * self._x + b * gauss(0.0, 1.0)
            self._y = lat.step(self._y, gauss(0.0, 1.0))
            self._z = lat.step(self._z, gauss(0.0, 1.0))
            gx.append(sigma * self._x)
            gy.append(sigma * lat.output(self._y))
            gz.append(sigma * lat.output(self._z))
