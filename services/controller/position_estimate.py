"""Relative position estimate from the flow alone (Section VI, eqs 34-35).

    (ξ~ - ξ~0) / h0 = ∫0^t w γ dτ,   γ(τ) = exp(-∫0^τ w_z dδ) = h(τ) / h0            (eq 34, eq 35)

ξ~ = ξ - ξ_G is the position of the vehicle relative to the deck (m, world NED; ξ~_z = -h for a
horizontal deck, so ξ~0 should have z = -h0). Since w h = v - v_deck, h0 w γ is the relative
velocity and γ h0 estimates h.

Discrete update (trapezoid on both integrals, between consecutive samples given to `update`):
    Λ_k = Λ_{k-1} + (w_z,k + w_z,k-1)/2 Δt,          γ_k = exp(-Λ_k)                (eq 35)
    P_k = P_{k-1} + (w_k γ_k + w_{k-1} γ_{k-1})/2 Δt, ξ~_k = ξ~0 + h0 P_k             (eq 34)
The error is second order in Δt for smooth flow. A gap (skipped samples) is bridged by the same
trapezoid, i.e. linear interpolation of the flow. The first sample anchors t = 0 of the integrals.

A gap without usable flow (the failsafe) is bridged instead by `coast` on a relative velocity
estimate v~ (velocity_estimate.py): h' = -v~_z (eq 23: w_z h = -hdot), ξ~' = v~; the next sample
then anchors the trapezoid again, so the flow resumes eq 34 from the carried estimate.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from services.controller.hover import Vec3, vec3


class PositionEstimator:
    """Integrates eq 34-35 from timestamped flow samples."""

    def __init__(self, xi0: Sequence[float], h0: float) -> None:
        self._xi0: Vec3 = (0.0, 0.0, 0.0)
        self._h0 = 1.0
        self.reset(xi0, h0)

    def reset(self, xi0: Sequence[float] | None = None, h0: float | None = None) -> None:
        """Restart the integrals; the next sample is t = 0 with ξ~ = ξ~0, h = h0."""
        if h0 is not None:
            if not (math.isfinite(h0) and h0 > 0.0):
                raise ValueError(f"h0 must be positive and finite, got {h0}")
            self._h0 = float(h0)
        if xi0 is not None:
            self._xi0 = vec3(xi0)
        self._log = 0.0  # Λ = ∫ w_z dδ (1)
        self._p = [0.0, 0.0, 0.0]  # P = ∫ w γ dτ (1)
        self._prev: tuple[float, Vec3, float] | None = None  # (stamp, w, γ)
        self._t: float | None = None  # time of the estimate (last sample or coast)

    @property
    def started(self) -> bool:
        """At least one sample received since the last reset."""
        return self._t is not None

    @property
    def time(self) -> float | None:
        """(s) time of the estimate: the last sample's stamp, or the end of the last coast."""
        return self._t

    @property
    def h0(self) -> float:
        return self._h0

    @property
    def xi0(self) -> Vec3:
        return self._xi0

    @property
    def gamma(self) -> float:
        """γ = h / h0 of eq 35 (1)."""
        return math.exp(-self._log)  # eq 35

    @property
    def height(self) -> float:
        """γ h0: the estimate of h (m)."""
        return self.gamma * self._h0  # eq 35

    @property
    def position(self) -> Vec3:
        """ξ~ estimate (m, world NED)."""
        h0, p, xi0 = self._h0, self._p, self._xi0
        return (xi0[0] + h0 * p[0], xi0[1] + h0 * p[1], xi0[2] + h0 * p[2])  # eq 34

    def update(self, stamp: float, w: Sequence[float]) -> None:
        """Add one flow sample (stamp in s, w in 1/s world NED). Old or repeated stamps are ignored."""
        w3 = vec3(w)
        if self._prev is None:
            self._prev = (stamp, w3, self.gamma)
            self._t = stamp if self._t is None else max(self._t, stamp)
            return
        t_prev, w_prev, g_prev = self._prev
        dt = stamp - t_prev
        if dt <= 0.0:
            return
        self._log += 0.5 * (w3[2] + w_prev[2]) * dt  # ∫ w_z dδ, eq 35
        g = math.exp(-self._log)  # eq 35
        for i in range(3):
            self._p[i] += 0.5 * (w3[i] * g + w_prev[i] * g_prev) * dt  # ∫ w γ dτ, eq 34
        self._prev = (stamp, w3, g)
        self._t = stamp

    def coast(self, t: float, displacement: Callable[[float, float], Sequence[float]],
              min_height: float = 0.01) -> None:
        """Carry the estimate from its time to t by displacement(t_est, t) = ∫ v~ dτ (m, world NED),
        v~ a relative velocity estimate (see the module doc); h_est stays >= min_height. Does nothing
        before the first sample."""
        if self._t is None or t <= self._t:
            return
        d = vec3(displacement(self._t, t))
        h = max(self.height - d[2], min_height)  # hdot = -w_z h = -v~_z (eq 23)
        self._log = -math.log(h / self._h0)  # γ = h / h0 (eq 35)
        for i in range(3):
            self._p[i] += d[i] / self._h0  # ξ~' = h0 (w γ) = v~ (eq 34)
        self._prev = None
        self._t = t
