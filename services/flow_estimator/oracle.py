"""Oracle flow: the average optical flow computed from ground truth (eqs 7 and 23).

w = (v - v_deck) / h + noise, with h = z_G - z the height above the deck (world NED, z down).
Used to validate the control laws without vision in the loop.
"""

from __future__ import annotations

import random
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class OracleSample:
    w: tuple[float, float, float]
    h: float


class OracleFlow:
    def __init__(self, noise_std: float, seed: int) -> None:
        self.noise_std = noise_std
        self._rng = random.Random(f"oracle-flow/{seed}")

    def measure(self, vehicle_position: tuple[float, float, float],
                vehicle_velocity: tuple[float, float, float],
                deck_z: float, deck_velocity: tuple[float, float, float]) -> OracleSample | None:
        """w of eq 23, or None when the vehicle is not above the deck (h <= 0: no valid flow)."""
        h = deck_z - vehicle_position[2]
        if h <= 1e-6:
            return None
        n = self.noise_std
        g = self._rng.gauss
        w = tuple((vehicle_velocity[i] - deck_velocity[i]) / h + (g(0.0, n) if n > 0 else 0.0)
                  for i in range(3))  # eq 7 with the relative velocity, eq 23
        return OracleSample((w[0], w[1], w[2]), h)
