"""Hover law of Theorem 3.1: the PI on the inertial average optical flow (eq 8), with output limits.

    u = kP w + kI ∫0^t w dτ + m g e3                                            (eq 8)

w is the flow of eq 7 (1/s, world NED), u the thrust vector of eq 5 (N, world NED, u_z > 0 in hover).

Discrete form, run at the controller rate on the latest flow sample:

* Integration rule: trapezoid between the two consecutive flow samples *used* by the controller,
  I_k = I_{k-1} + (w_k + w_{k-1}) / 2 * (s_k - s_{k-1}), with s the sample stamps (exposure times), so the
  interval is the actual one between samples, not the nominal period. A step that reuses the same
  sample (same stamp) does not integrate again (zero-order hold of the flow); an out-of-order sample
  (older stamp) is not integrated; a gap longer than `max_gap` re-anchors without integrating.
  Continuous time: ∫ w_z dτ = ln(d0 / d) exactly, which gives the equilibrium d_inf = d0 exp(-Δz/kI)
  of eq 11 in NED (η = e3, d = h): a downward disturbance Δz > 0 makes the vehicle settle lower.
* Anti-windup: (1) clamp, per axis, |kI I_i| <= integral_bound (N); (2) conditional integration: when
  the limited output differs from the raw one, an axis is not integrated if its increment would push
  the raw output further into the limit ((u_raw_i - u_i) * ΔI_i > 0).
* Limits (ThrustLimits.apply): vertical priority, u_z clipped to [min_thrust_z, max_thrust], then the
  horizontal part scaled down to the smaller of u_z tan(max_tilt) and sqrt(max_thrust^2 - u_z^2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

Vec3 = tuple[float, float, float]
AXES = "xyz"
ZERO3: Vec3 = (0.0, 0.0, 0.0)


def vec3(v: Sequence[float]) -> Vec3:
    """Any 3-sequence (list, tuple, numpy array) as a tuple of floats."""
    if len(v) != 3:
        raise ValueError(f"expected 3 components, got {len(v)}")
    return (float(v[0]), float(v[1]), float(v[2]))


def _axes(axes: str) -> tuple[int, ...]:
    bad = [a for a in axes if a not in AXES]
    if bad:
        raise ValueError(f"unknown axis {''.join(bad)!r} (expected letters of 'xyz')")
    return tuple(AXES.index(a) for a in axes)


@dataclass(frozen=True)
class ThrustLimits:
    """Limits on the thrust vector command u (N, world NED)."""

    max_thrust: float = 18.0  # (N) max |u|, about 2.2 m g for m = 0.85 kg
    min_thrust_z: float = 1.0  # (N) min u_z > 0: the vehicle cannot pull down
    max_tilt: float = math.radians(30.0)  # (radians) max angle between u and e3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_thrust_z) and self.min_thrust_z > 0.0):
            raise ValueError(f"min_thrust_z must be positive and finite, got {self.min_thrust_z}")
        if not (math.isfinite(self.max_thrust) and self.max_thrust > self.min_thrust_z):
            raise ValueError(f"max_thrust must be finite and > min_thrust_z, got {self.max_thrust}")
        if not 0.0 < self.max_tilt < math.pi / 2:
            raise ValueError(f"max_tilt must be in (0, pi/2) rad, got {self.max_tilt}")

    def apply(self, u: Sequence[float]) -> Vec3:
        """Limited u, vertical component first (see module doc)."""
        ux, uy, uz = vec3(u)
        uz = min(max(uz, self.min_thrust_z), self.max_thrust)
        h_max = min(uz * math.tan(self.max_tilt), math.sqrt(max(self.max_thrust**2 - uz * uz, 0.0)))
        h = math.hypot(ux, uy)
        if h > h_max:
            s = h_max / h
            ux, uy = ux * s, uy * s
        return (ux, uy, uz)


@dataclass(frozen=True)
class PIOutput:
    """Result of one HoverPI.update."""

    u: Vec3  # (N) command after limits
    u_raw: Vec3  # (N) command before limits
    saturated: bool  # limits changed the command
    integrated: tuple[bool, bool, bool]  # axes whose integral moved in this update


class HoverPI:
    """The PI of eq 8 with per-axis integral state, anti-windup and output limits.

    Usage: one `update(w, stamp)` per controller step with the latest flow sample. The landing law
    (eq 25) reuses this object for the lateral axes by passing `u_z`, which replaces the vertical
    component of eq 8 and leaves the vertical integral untouched (eq 25 has no integral).
    """

    def __init__(
        self,
        mass: float,
        gravity: float,
        kp: float,
        ki: float,
        integral_bound: float,
        limits: ThrustLimits | None = None,
        max_gap: float = math.inf,
    ) -> None:
        for name, value in (("mass", mass), ("gravity", gravity), ("integral_bound", integral_bound)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if not max_gap > 0.0:
            raise ValueError(f"max_gap must be positive, got {max_gap}")
        self.mass = mass
        self.gravity = gravity
        self.integral_bound = integral_bound  # (N) bound on |kI I_i|
        self.limits = limits if limits is not None else ThrustLimits()
        self.max_gap = max_gap  # (s) longer gaps between samples are not integrated
        self._kp = 0.0
        self._ki = 1.0
        self.set_gains(kp, ki)
        self._integral: list[float] = [0.0, 0.0, 0.0]
        self._frozen = [False, False, False]
        self._prev: tuple[float, Vec3] | None = None  # (stamp, w) of the last sample used

    # -- gains -------------------------------------------------------------------------------------
    @property
    def kp(self) -> float:
        """k_P of eq 8 (N s)."""
        return self._kp

    @property
    def ki(self) -> float:
        """k_I of eq 8 (N)."""
        return self._ki

    def set_gains(self, kp: float | None = None, ki: float | None = None) -> None:
        """Change k_P and/or k_I (positive, finite).

        Bumpless: a k_I change rescales the integral state so that the integral term kI I (N) and
        hence u are unchanged at the switch.
        """
        for name, value in (("kp", kp), ("ki", ki)):
            if value is not None and not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if kp is not None:
            self._kp = float(kp)
        if ki is not None:
            if hasattr(self, "_integral"):
                scale = self._ki / ki
                self._integral = [i * scale for i in self._integral]
            self._ki = float(ki)

    # -- integral state ----------------------------------------------------------------------------
    @property
    def integral(self) -> Vec3:
        """The integral state I ≈ ∫ w dτ of eq 8 (1), per axis."""
        return (self._integral[0], self._integral[1], self._integral[2])

    @property
    def integral_term(self) -> Vec3:
        """kI I (N)."""
        return (self._ki * self._integral[0], self._ki * self._integral[1], self._ki * self._integral[2])

    @property
    def frozen(self) -> tuple[bool, bool, bool]:
        return (self._frozen[0], self._frozen[1], self._frozen[2])

    def reset(self, integral: Sequence[float] = ZERO3) -> None:
        """Set the integral state (default 0, i.e. ∫_0^t starts now) and forget the last sample."""
        bound = self.integral_bound / self._ki
        self._integral = [min(max(i, -bound), bound) for i in vec3(integral)]
        self._prev = None

    def freeze(self, axes: str = AXES) -> None:
        """Stop integrating on the given axes ('xyz', 'z', ...); the state is held."""
        for i in _axes(axes):
            self._frozen[i] = True

    def unfreeze(self, axes: str = AXES) -> None:
        for i in _axes(axes):
            self._frozen[i] = False

    def restart_sampling(self) -> None:
        """Forget the last sample: the next update anchors the trapezoid and does not integrate."""
        self._prev = None

    # -- law -----------------------------------------------------------------------------------------
    def feedback(self, w: Sequence[float], integral: Sequence[float] | None = None) -> Vec3:
        """Raw eq 8 (no limits) for flow w and the given (default: current) integral state."""
        wx, wy, wz = vec3(w)
        ix, iy, iz = vec3(integral) if integral is not None else self.integral
        kp, ki = self._kp, self._ki
        return (
            kp * wx + ki * ix,  # eq 8
            kp * wy + ki * iy,  # eq 8
            kp * wz + ki * iz + self.mass * self.gravity,  # eq 8
        )

    def update(self, w: Sequence[float], stamp: float, u_z: float | None = None) -> PIOutput:
        """Integrate to the sample (w, stamp) and return the limited command.

        u_z: when given, replaces the vertical component of eq 8 (landing law eq 25) and the
        vertical integral is not updated.
        """
        w3 = vec3(w)
        cand = list(self._integral)
        dt = None if self._prev is None else stamp - self._prev[0]
        integrate = dt is not None and 0.0 < dt <= self.max_gap
        if integrate:
            assert self._prev is not None and dt is not None
            w_prev = self._prev[1]
            bound = self.integral_bound / self._ki
            for i in range(3):
                if self._frozen[i] or (u_z is not None and i == 2):
                    continue
                value = cand[i] + 0.5 * (w3[i] + w_prev[i]) * dt  # trapezoid of ∫ w dτ, eq 8
                cand[i] = min(max(value, -bound), bound)  # anti-windup clamp
        raw, lim = self._output(w3, cand, u_z)
        if lim != raw:  # conditional integration: do not wind further into the limit
            changed = False
            for i in range(3):
                if (raw[i] - lim[i]) * (cand[i] - self._integral[i]) > 0.0:
                    cand[i] = self._integral[i]
                    changed = True
            if changed:
                raw, lim = self._output(w3, cand, u_z)
        moved = (cand[0] != self._integral[0], cand[1] != self._integral[1], cand[2] != self._integral[2])
        self._integral = cand
        if dt is None or dt > 0.0:
            self._prev = (stamp, w3)
        return PIOutput(u=lim, u_raw=raw, saturated=lim != raw, integrated=moved)

    def _output(self, w: Vec3, integral: Sequence[float], u_z: float | None) -> tuple[Vec3, Vec3]:
        raw = self.feedback(w, integral)
        if u_z is not None:
            raw = (raw[0], raw[1], float(u_z))
        return raw, self.limits.apply(raw)
