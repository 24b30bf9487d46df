"""The closed-loop failsafe ("land", as PX4's Land failsafe with MPC_LAND_SPEED): without usable flow,
fly a velocity loop on the IMU velocity estimate v (velocity_estimate.py) and come down slowly.

    v_ref = (0, 0, s(t))      lateral velocity held at zero; s = 0 for hold_time (height held), then
                              descent_speed, or slow_speed once h_est < slow_height; s rises at most
                              at ramp (m/s^2) and drops at once; never negative, so it never climbs
    e = v - v_ref
    u = Δ + m g e3 + m (K_v e + K_i ∫e dτ)                                       (then the limits)

Δ is the hover integral's estimate of the disturbance, kI ∫w of eq 8 (at a hover equilibrium
u = m g e3 + Δ exactly); ∫e takes out what that estimate misses (it starts at 0 at entry and is
bounded by integral_bound / m). With m v' = m g e3 - u + Δ_true the loop is
e'' + K_v e' + K_i e = 0: K_v = 2.5 1/s, K_i = 1.5 1/s^2 damp it critically (ζ = 1.02).

A failsafe entered again within REENTRY (5 s) of the end of the last one skips the hold: a flow
that comes and goes would otherwise stall the descent in repeated holds.

h_est is eq 34's estimate carried through the gap on the estimated relative velocity
(PositionEstimator.coast). Touchdown relative to the deck is about the set speed plus the deck's
own speed (0.19 m/s at most in the default sea state) plus the estimate's error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from protocol.schema_fields import schema_field
from services.controller.hover import ThrustLimits, Vec3, vec3

F = "controller.failsafe"

REENTRY = 5.0  # (s) see the module doc


@dataclass(frozen=True)
class LandFailsafeConfig:
    hold_time: float = schema_field(F, 1.0)  # (s) height held first: a short flow gap ends where it began
    descent_speed: float = schema_field(F, 0.2)  # (m/s)
    slow_speed: float = schema_field(F, 0.08)  # (m/s) below slow_height
    slow_height: float = schema_field(F, 0.6)  # (m) estimated h
    ramp: float = schema_field(F, 0.5)  # (m/s^2) how fast the descent speed is taken up
    speed_gain: float = schema_field(F, 2.5)  # (1/s) K_v
    speed_integral_gain: float = schema_field(F, 1.5)  # (1/s^2) K_i
    integral_bound: float = schema_field("controller.hover", 3.0)  # (N) bound on |m K_i ∫e| per axis

    def __post_init__(self) -> None:
        for name in ("descent_speed", "slow_speed", "ramp", "speed_gain"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        for name in ("hold_time", "slow_height", "speed_integral_gain", "integral_bound"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")


class LandFailsafe:
    """The law of the module doc; `start` at entry, then one `command` per controller step."""

    def __init__(self, config: LandFailsafeConfig | None = None) -> None:
        self.config = config if config is not None else LandFailsafeConfig()
        self._t0 = 0.0
        self._t: float | None = None
        self._speed = 0.0
        self._integral = [0.0, 0.0, 0.0]

    @property
    def speed_setpoint(self) -> float:
        """s (m/s, down) of the last command."""
        return self._speed

    def stage(self, t: float) -> str:
        return "hold" if t - self._t0 < self.config.hold_time else "descent"

    def start(self, t: float, hold: bool = True) -> None:
        """Enter at time t; hold=False skips the height hold (a failsafe again soon after the last)."""
        self._t0 = t if hold else t - self.config.hold_time
        self._t = None
        self._speed = 0.0
        self._integral = [0.0, 0.0, 0.0]

    def target_speed(self, t: float, h_est: float) -> float:
        c = self.config
        if t - self._t0 < c.hold_time:
            return 0.0
        return c.slow_speed if h_est < c.slow_height else c.descent_speed

    def command(self, t: float, velocity: Sequence[float], h_est: float, disturbance: Sequence[float],
                mass: float, gravity: float, limits: ThrustLimits) -> Vec3:
        """Thrust vector (N, world NED) at time t from the velocity estimate (m/s), eq 35's h_est (m)
        and the disturbance estimate Δ (N)."""
        c = self.config
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        target = self.target_speed(t, h_est)
        self._speed = target if target <= self._speed else min(target, self._speed + c.ramp * dt)
        v = vec3(velocity)
        d = vec3(disturbance)
        ref = (0.0, 0.0, self._speed)
        bound = c.integral_bound / (mass * c.speed_integral_gain) if c.speed_integral_gain > 0.0 else 0.0
        u = []
        for i in range(3):
            e = v[i] - ref[i]
            self._integral[i] = min(max(self._integral[i] + e * dt, -bound), bound)
            feedback = mass * (c.speed_gain * e + c.speed_integral_gain * self._integral[i])
            u.append(d[i] + feedback + (mass * gravity if i == 2 else 0.0))
        return limits.apply((u[0], u[1], u[2]))
