"""The landing gain condition of Theorem 4.1 (eq 26).

    k > k_min = (|Δz|max + m |zG''|max) / (m ω*)                                 (eq 26)

When it holds, α(t) of eq 29 stays in [α_min, α_max] with
α_min = ω* - (|Δz|max / (m k) + |zG''|max / k) > 0, and h decays exponentially to 0.
For a deck moving as zG = a sin(2π f t), |zG''|max = a (2π f)^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class GainCondition:
    """Result of the check of eq 26."""

    k: float  # (1/s) landing gain in use
    k_min: float  # (1/s) lower bound of eq 26
    margin: float  # (1) k / k_min; inf when k_min = 0
    ok: bool  # k > k_min (strict, as in eq 26)
    alpha_min: float  # (1/s) worst-case decay rate of h (eq 29); > 0 iff ok
    alpha_max: float  # (1/s) best-case decay rate of h (eq 29)


def sine_deck_accel_bound(amplitude: float, frequency_hz: float) -> float:
    """|zG''|max (m/s^2) for zG = a sin(2π f t)."""
    return abs(amplitude) * (2.0 * math.pi * frequency_hz) ** 2


FIG1_DECK_ACCEL = sine_deck_accel_bound(0.1, 0.3)  # (m/s^2) |zG''|max of the Fig 1 deck, 0.355


def k_min(omega_star: float, mass: float, disturbance_bound_z: float, deck_accel_bound: float) -> float:
    """Lower bound of the landing gain k (1/s) of eq 26."""
    if not (omega_star > 0.0 and mass > 0.0):
        raise ValueError(f"omega_star and mass must be positive, got {omega_star}, {mass}")
    return (abs(disturbance_bound_z) + mass * abs(deck_accel_bound)) / (mass * omega_star)  # eq 26


def check_gain(k: float, omega_star: float, mass: float, disturbance_bound_z: float,
               deck_accel_bound: float) -> GainCondition:
    """Evaluate eq 26 for gain k."""
    kmin = k_min(omega_star, mass, disturbance_bound_z, deck_accel_bound)
    spread = (abs(disturbance_bound_z) / mass + abs(deck_accel_bound)) / k  # bound of |α - ω*|, eq 29
    return GainCondition(
        k=k,
        k_min=kmin,
        margin=k / kmin if kmin > 0.0 else math.inf,
        ok=k > kmin,  # eq 26
        alpha_min=omega_star - spread,
        alpha_max=omega_star + spread,
    )


def gain_warning(cond: GainCondition, omega_star: float | None = None) -> str:
    """Human-readable warning when eq 26 fails, "" when it holds."""
    if cond.ok:
        return ""
    at = f" at omega*={omega_star:g} 1/s" if omega_star is not None else ""
    return (f"landing gain condition eq 26 violated: k={cond.k:g} 1/s <= k_min={cond.k_min:.3g} 1/s{at} "
            f"(margin {cond.margin:.2f}); h may oscillate or stop decaying "
            f"(alpha_min={cond.alpha_min:.3g} 1/s)")
