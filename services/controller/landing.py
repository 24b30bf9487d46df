"""Landing law of Theorem 4.1 (eq 25) with the lateral hover law kept on (Remark 4.2).

    u_z = m k (w_z - ω*) + m g                                                   (eq 25)
    u_x, u_y: eq 8 with the same HoverPI (gains and integral state) as in hover

With w_z = -hdot/h (eq 23) the height obeys m hddot = -m k (hdot/h + α(t)) (eq 29),
α = ω* + Δz/(m k) - zG''/k, so h decays exponentially at rate α when α > 0, which the gain
condition eq 26 guarantees.

Switch hover -> landing (continuity of u): the lateral components keep the same law and the same
integral state, so u_x, u_y are continuous. Eq 25 has no integral: the vertical integral of the
HoverPI is frozen (neither updated nor used) during landing and kept for a later return to hover.
u_z therefore steps at the switch from kP w_z + kI I_z + m g to m k (w_z - ω*) + m g; from a
converged hover (w_z ≈ 0, kI I_z ≈ Δz) the step is -(m k ω* + Δz), which starts the descent.

Climb-away (abort) uses the same law with a negative set-point -ω_abort: w_z -> -ω_abort - Δz/(m k),
i.e. h grows exponentially.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from services.controller.hover import HoverPI, PIOutput, vec3


def vertical_thrust(w_z: float, omega_star: float, k: float, mass: float, gravity: float) -> float:
    """u_z of eq 25 (N, world NED, positive up-thrust)."""
    return mass * k * (w_z - omega_star) + mass * gravity  # eq 25


def height_rate(omega_star: float, k: float, mass: float, disturbance_z: float = 0.0,
                deck_accel_z: float = 0.0) -> float:
    """α(t) of eq 29: the exponential decay rate of h (1/s) for the given Δz (N) and zG'' (m/s^2)."""
    return omega_star + disturbance_z / (mass * k) - deck_accel_z / k  # eq 29


class LandingLaw:
    """Eq 25 on the vertical axis, eq 8 (shared HoverPI) on the lateral axes."""

    def __init__(self, hover: HoverPI, k: float, omega_star: float) -> None:
        self.hover = hover
        self._k = 0.0
        self._omega_star = 0.0
        self.set_gains(k=k, omega_star=omega_star)

    @property
    def k(self) -> float:
        """Gain k of eq 25 (1/s)."""
        return self._k

    @property
    def omega_star(self) -> float:
        """Set-point ω* of eq 25 (1/s)."""
        return self._omega_star

    def set_gains(self, k: float | None = None, omega_star: float | None = None) -> None:
        for name, value in (("k", k), ("omega_star", omega_star)):
            if value is not None and not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if k is not None:
            self._k = float(k)
        if omega_star is not None:
            self._omega_star = float(omega_star)

    def vertical(self, w_z: float, omega_star: float | None = None) -> float:
        """u_z of eq 25 with this law's k and ω* (or an override, e.g. -ω_abort)."""
        target = self._omega_star if omega_star is None else omega_star
        return vertical_thrust(w_z, target, self._k, self.hover.mass, self.hover.gravity)  # eq 25

    def update(self, w: Sequence[float], stamp: float, omega_star: float | None = None) -> PIOutput:
        """One step: lateral eq 8 (integrating x, y), vertical eq 25, then the thrust limits.

        omega_star: set-point override; a negative value climbs away (abort).
        """
        w3 = vec3(w)
        return self.hover.update(w3, stamp, u_z=self.vertical(w3[2], omega_star))
