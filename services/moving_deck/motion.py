"""Motion of the deck surface in world NED: the z_G(t) of eq 22 plus lateral motion.

Each axis is a sum of components:
  Term              a cos(2 pi f t + phi), eq 22 (the paper's Fig 1 a sin(2 pi f t) is phi = -pi/2);
  VelocitySegment   a constant velocity held over a time window.
Either can be active only in a window [start, stop), entered and left through a taper of `ramp`
seconds. The taper is the quintic smoothstep 10 s^3 - 15 s^4 + 6 s^5, whose first and second
derivatives vanish at both ends: z_G stays C2 as Section IV assumes (a raised cosine would leave
a jump in z_G''). ramp = 0 is a hard switch: z_G or z_G' jumps at that instant (harmless at the
start of the run, e.g. the Fig 1 sine switched on at t = 0, but not C2 elsewhere). All derivatives
returned by state() are analytic, tapers included; at a hard switch they are one-sided.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

Vec3 = tuple[float, float, float]
_INF = math.inf
# sup |S^(j)| of the smoothstep over [0, 1], j = 0..4, for derivative bounds.
_SMOOTHSTEP_SUP = (1.0, 15.0 / 8.0, 10.0 / math.sqrt(3.0), 60.0, 360.0)
_MAX_SAMPLES = 2_000_001


class DeckState(NamedTuple):
    position: Vec3  # m, world NED
    velocity: Vec3  # m/s
    acceleration: Vec3  # m/s^2


class DeckBounds(NamedTuple):
    """Vertical bounds for the gain condition eq 26 (see DeckMotion.bounds)."""

    max_acceleration: float  # |z_G''|max
    max_velocity: float  # |z_G'|max
    max_displacement: float  # max |z_G - z0|


def _clip(x: Any, lo: float, hi: float) -> Any:
    # Scalars take the math path: numpy scalar arithmetic is ~10x slower per call.
    if isinstance(x, np.ndarray):
        return np.clip(x, lo, hi)
    return min(max(x, lo), hi)


def _cos_sin(x: Any) -> tuple[Any, Any]:
    if isinstance(x, np.ndarray):
        return np.cos(x), np.sin(x)
    return math.cos(x), math.sin(x)


def _indicator(x: Any, strict: bool) -> Any:
    """1 where x >= 0 (x > 0 if strict), else 0."""
    if isinstance(x, np.ndarray):
        return np.where(x > 0.0 if strict else x >= 0.0, 1.0, 0.0)
    return 1.0 if (x > 0.0 if strict else x >= 0.0) else 0.0


def _smoothstep(tau: Any) -> tuple[Any, Any, Any]:
    """S, S', S'' (with respect to tau) for tau already clipped to [0, 1]."""
    one_m = 1.0 - tau
    return (
        tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau)),
        30.0 * tau * tau * one_m * one_m,
        60.0 * tau * one_m * (1.0 - 2.0 * tau),
    )


@dataclass(frozen=True, kw_only=True)
class _Window:
    start: float = -_INF
    stop: float = _INF
    ramp: float = 0.0

    def _check(self, what: str) -> None:
        if not self.start < self.stop:
            raise ValueError(f"{what}: start must be < stop")
        if self.ramp < 0.0:
            raise ValueError(f"{what}: ramp must be >= 0")
        if self.stop - self.start < 2.0 * self.ramp:
            raise ValueError(f"{what}: window shorter than its two ramps")

    @property
    def windowed(self) -> bool:
        return math.isfinite(self.start) or math.isfinite(self.stop)

    def edges(self) -> list[float]:
        """Finite times where the envelope changes regime."""
        out = []
        if math.isfinite(self.start):
            out += [self.start, self.start + self.ramp]
        if math.isfinite(self.stop):
            out += [self.stop - self.ramp, self.stop]
        return out

    def envelope(self, t: Any) -> tuple[Any, Any, Any]:
        """E, E', E'' of the window at t (E = 1 inside, 0 outside, smoothstep on the ramps)."""
        e, e1, e2 = 1.0, 0.0, 0.0
        r = self.ramp
        if math.isfinite(self.start):
            if r > 0.0:
                s, s1, s2 = _smoothstep(_clip((t - self.start) / r, 0.0, 1.0))
                e, e1, e2 = s, s1 / r, s2 / (r * r)
            else:
                e = _indicator(t - self.start, strict=False)
        if math.isfinite(self.stop):
            if r > 0.0:
                s, s1, s2 = _smoothstep(_clip((self.stop - t) / r, 0.0, 1.0))
                d1, d2 = -s1 / r, s2 / (r * r)  # d/dt of S((stop - t) / r)
                e, e1, e2 = e * s, e1 * s + e * d1, e2 * s + 2.0 * e1 * d1 + e * d2
            else:
                e = e * _indicator(self.stop - t, strict=True)
        return e, e1, e2

    def envelope_sup(self, j: int) -> float:
        """sup |E^(j)| (the two ramps never overlap, so one ramp's sup is the sup).

        A hard switch contributes nothing between its edges: the jump itself is left out.
        """
        if j == 0:
            return 1.0
        if not self.windowed or self.ramp == 0.0:
            return 0.0
        return _SMOOTHSTEP_SUP[j] / self.ramp**j


@dataclass(frozen=True)
class Term(_Window):
    """amplitude * cos(2 pi frequency_hz t + phase) inside the window (eq 22)."""

    amplitude: float  # m
    frequency_hz: float  # Hz
    phase: float = 0.0  # rad

    def __post_init__(self) -> None:
        self._check("Term")
        if self.frequency_hz < 0.0:
            raise ValueError("Term: frequency_hz must be >= 0")

    def evaluate(self, t: Any) -> tuple[Any, Any, Any]:
        w = 2.0 * math.pi * self.frequency_hz
        arg = w * t + self.phase
        c, s = _cos_sin(arg)
        f0, f1, f2 = self.amplitude * c, -self.amplitude * w * s, -self.amplitude * w * w * c
        if not self.windowed:
            return f0, f1, f2
        e0, e1, e2 = self.envelope(t)
        return f0 * e0, f1 * e0 + f0 * e1, f2 * e0 + 2.0 * f1 * e1 + f0 * e2

    def derivative_sup(self, n: int) -> float:
        """Upper bound of |d^n/dt^n| of the term, by Leibniz on cos * envelope."""
        w = 2.0 * math.pi * self.frequency_hz
        return abs(self.amplitude) * sum(
            math.comb(n, j) * w ** (n - j) * self.envelope_sup(j) for j in range(n + 1)
        )


@dataclass(frozen=True)
class VelocitySegment(_Window):
    """Constant velocity inside the window; the displacement stays after it ends."""

    velocity: float  # m/s

    def __post_init__(self) -> None:
        if not math.isfinite(self.start):
            raise ValueError("VelocitySegment: start must be finite")
        self._check("VelocitySegment")

    def evaluate(self, t: Any) -> tuple[Any, Any, Any]:
        r = self.ramp
        e0, e1, _ = self.envelope(t)
        v = self.velocity
        if r == 0.0:
            return v * _clip(t - self.start, 0.0, self.stop - self.start), v * e0, v * e1
        # Integral of the envelope: r P(tau) on each ramp (P' = S, P(1) = 1/2), plus the plateau.
        tau_up = _clip((t - self.start) / r, 0.0, 1.0)
        integral = r * tau_up**4 * (2.5 + tau_up * (-3.0 + tau_up))
        if math.isfinite(self.stop):
            integral = integral + _clip(t - self.start - r, 0.0, self.stop - self.start - 2.0 * r)
            tau_dn = _clip((t - self.stop + r) / r, 0.0, 1.0)
            integral = integral + r * (tau_dn - tau_dn**4 * (2.5 + tau_dn * (-3.0 + tau_dn)))
        else:
            integral = integral + _clip(t - self.start - r, 0.0, _INF)
        return v * integral, v * e0, v * e1

    def derivative_sup(self, n: int) -> float:
        if n == 0:
            if not math.isfinite(self.stop):
                return _INF
            return abs(self.velocity) * (self.stop - self.start - self.ramp)
        return abs(self.velocity) * self.envelope_sup(n - 1)

    @property
    def displacement(self) -> float:
        """Total displacement once the segment is over (inf if it never ends)."""
        return self.derivative_sup(0) * math.copysign(1.0, self.velocity)


Component = Term | VelocitySegment

_TERM_KEYS = {"amplitude", "frequency_hz", "phase", "start", "stop", "ramp"}
_SEGMENT_KEYS = {"velocity", "start", "stop", "ramp"}


def component_from_dict(d: Mapping[str, Any]) -> Component:
    """A Term from keys amplitude, frequency_hz, phase, start, stop, ramp, or a VelocitySegment
    from keys velocity, start, stop, ramp. Times in s, phase in rad; missing start/stop = forever."""
    keys = set(d) - {"axis"}
    cls: type[VelocitySegment] | type[Term]
    if "velocity" in keys:
        cls, allowed = VelocitySegment, _SEGMENT_KEYS
    else:
        cls, allowed = Term, _TERM_KEYS
    unknown = keys - allowed
    if unknown:
        raise ValueError(f"unknown deck motion keys {sorted(unknown)} for {cls.__name__}")
    return cls(**{k: float(d[k]) for k in keys})


class DeckMotion:
    """Deck surface position over time: (x0 + sum x, y0 + sum y, z0 + sum z), world NED.

    The deck stays horizontal (the target plane of Section IV), so its attitude is the identity.
    """

    def __init__(
        self,
        vertical: Iterable[Component] = (),
        lateral_x: Iterable[Component] = (),
        lateral_y: Iterable[Component] = (),
        z0: float = 0.0,
        x0: float = 0.0,
        y0: float = 0.0,
    ) -> None:
        self.vertical: tuple[Component, ...] = tuple(vertical)
        self.lateral_x: tuple[Component, ...] = tuple(lateral_x)
        self.lateral_y: tuple[Component, ...] = tuple(lateral_y)
        self.origin: Vec3 = (x0, y0, z0)

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> DeckMotion:
        """From plain dicts (e.g. a TOML table):

            {"z0": 0.0, "x0": 0.0, "y0": 0.0,
             "vertical": [{"amplitude": 0.1, "frequency_hz": 0.3, "phase": -1.5708,
                           "start": 100.0, "ramp": 2.0}],
             "lateral": [{"axis": "y", "amplitude": 0.5, "frequency_hz": 0.05,
                          "start": 0.0, "stop": 100.0, "ramp": 5.0},
                         {"axis": "x", "velocity": 0.2, "start": 10.0, "stop": 20.0, "ramp": 1.0}]}

        Every key is optional; unknown keys raise ValueError.
        """
        unknown = set(config) - {"z0", "x0", "y0", "vertical", "lateral"}
        if unknown:
            raise ValueError(f"unknown deck motion keys {sorted(unknown)}")
        lateral: dict[str, list[Component]] = {"x": [], "y": []}
        for d in config.get("lateral", ()):
            axis = d.get("axis")
            if axis not in lateral:
                raise ValueError(f"lateral component needs axis 'x' or 'y', got {axis!r}")
            lateral[axis].append(component_from_dict(d))
        return cls(
            vertical=[component_from_dict(d) for d in config.get("vertical", ())],
            lateral_x=lateral["x"],
            lateral_y=lateral["y"],
            z0=float(config.get("z0", 0.0)),
            x0=float(config.get("x0", 0.0)),
            y0=float(config.get("y0", 0.0)),
        )

    def state(self, t: float) -> DeckState:
        """Position, velocity and acceleration of the deck at t (exact derivatives)."""
        axes = [_sum_axis(comps, t) for comps in (self.lateral_x, self.lateral_y, self.vertical)]
        return DeckState(
            (self.origin[0] + axes[0][0], self.origin[1] + axes[1][0], self.origin[2] + axes[2][0]),
            (axes[0][1], axes[1][1], axes[2][1]),
            (axes[0][2], axes[1][2], axes[2][2]),
        )

    def vertical_arrays(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """z_G - z0, z_G', z_G'' on an array of times (vectorised, for plots and bounds)."""
        t = np.asarray(t, dtype=float)
        out = [np.zeros_like(t), np.zeros_like(t), np.zeros_like(t)]
        for c in self.vertical:
            for k, x in enumerate(c.evaluate(t)):
                out[k] = out[k] + x
        return out[0], out[1], out[2]

    def bounds(self) -> DeckBounds:
        """(max |z_G''|, max |z_G'|, max |z_G - z0|) over all time.

        Without windows (pure sums of eq 22) this is the closed form sum |a_i| (2 pi f_i)^k, which is
        the supremum for incommensurate frequencies and an upper bound otherwise. With windows, the
        times outside all window edges use that closed form for the components active there, and
        the span between the first and last edge is sampled with spacing at most delta, with
        samples on every edge (ramp ends included) and just before it. Between two samples each
        quantity f is smooth, so |f| <= max |f(samples)| + sup|f''| delta^2 / 8 (linear
        interpolation error); sup|f''| is bounded term by term (Leibniz on cosine times taper).
        The result is a guaranteed upper bound, within about 0.5 % of the true maximum: delta is
        1/100 of the shortest ramp and period (capped at 2e6 samples). A hard switch (ramp = 0)
        counts its values on both sides but not the impulse of z_G'' at the jump. A vertical
        constant-velocity segment that never stops makes the displacement bound infinite.
        """
        comps = self.vertical
        edges = sorted({e for c in comps for e in c.edges()})
        if not edges:
            return DeckBounds(*(_closed_form(comps, n) for n in (2, 1, 0)))
        # Before the first edge only components without a start are active, at full amplitude.
        before = [c for c in comps if not math.isfinite(c.start)]
        # After the last edge: endless components at full amplitude plus finished segments' offset.
        after = [c for c in comps if not math.isfinite(c.stop)]
        ended = [c for c in comps if isinstance(c, VelocitySegment) and math.isfinite(c.stop)]
        offset = sum(c.displacement for c in ended)
        outside = [
            max(_closed_form(before, n), _closed_form(after, n) + (abs(offset) if n == 0 else 0.0))
            for n in (2, 1, 0)
        ]
        if len(edges) == 1:
            return DeckBounds(*outside)
        scales = [c.ramp for c in comps if c.windowed and c.ramp > 0.0]
        scales += [1.0 / c.frequency_hz for c in comps if isinstance(c, Term) and c.frequency_hz > 0.0]
        span = edges[-1] - edges[0]
        delta = max(min(scales, default=span) / 100.0, span / _MAX_SAMPLES)
        pieces = []
        for a, b in itertools.pairwise(edges):
            piece = np.linspace(a, b, math.ceil((b - a) / delta) + 1)
            piece[-1] = np.nextafter(b, -np.inf)  # the left limit at b: a hard switch jumps at b
            pieces.append(piece)
        delta = max(float(np.max(np.diff(piece))) for piece in pieces)
        t = np.concatenate([*pieces, [edges[-1]]])
        pos, vel, acc = self.vertical_arrays(t)
        inside = []
        for n, x in ((2, acc), (1, vel), (0, pos)):
            curvature = sum(c.derivative_sup(n + 2) for c in comps)
            inside.append(float(np.max(np.abs(x))) + curvature * delta * delta / 8.0)
        return DeckBounds(*(max(a, b) for a, b in zip(inside, outside, strict=True)))


def _sum_axis(comps: Sequence[Component], t: float) -> tuple[float, float, float]:
    p = v = a = 0.0
    for c in comps:
        cp, cv, ca = c.evaluate(t)
        p += float(cp)
        v += float(cv)
        a += float(ca)
    return p, v, a


def _closed_form(comps: Iterable[Component], n: int) -> float:
    """sum over components of sup |d^n/dt^n| at full amplitude (n = 0: displacement)."""
    total = 0.0
    for c in comps:
        if isinstance(c, Term):
            total += abs(c.amplitude) * (2.0 * math.pi * c.frequency_hz) ** n
        else:  # an endless segment at full speed
            total += (_INF if n == 0 else abs(c.velocity)) if n <= 1 else 0.0
    return total
