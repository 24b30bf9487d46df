"""Landing-gear contact with the deck: deck extrapolation, touchdown time, contact events.

The deck is the horizontal plane z = z_G(t) of Section IV. The height above it is h = z_G - z
(positive above the deck, NED). Touchdown happens when the bottom of the landing gear reaches the
deck, h <= gear_height; the plant checks this at every internal step (see dynamics.Plant).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Vec3 = tuple[float, float, float]

TOUCHDOWN = "touchdown"
LIFTOFF = "liftoff"


@dataclass(frozen=True)
class ContactEvent:
    """One touchdown or lift-off, as published in rig_msgs/Contact.

    relative_velocity is v - v_deck in world NED at the event (z > 0: descending onto the deck);
    at lift-off it is zero because the vehicle moved with the deck until then.
    """

    kind: Literal["touchdown", "liftoff"]
    time: float
    height: float  # h = z_G - z at the event (the landing-gear height)
    relative_velocity: Vec3
    position: Vec3

    @property
    def in_contact(self) -> bool:
        return self.kind == TOUCHDOWN


class DeckTrack:
    """Latest known deck state, extrapolated linearly in time from its stamp."""

    __slots__ = ("t", "vx", "vy", "vz", "x", "y", "z")

    def __init__(
        self, t: float, z: float, vz: float, x: float = 0.0, y: float = 0.0, vx: float = 0.0, vy: float = 0.0
    ) -> None:
        self.t = t
        self.x, self.y, self.z = x, y, z
        self.vx, self.vy, self.vz = vx, vy, vz

    def z_at(self, t: float) -> float:
        return self.z + self.vz * (t - self.t)

    def position_at(self, t: float) -> Vec3:
        dt = t - self.t
        return (self.x + self.vx * dt, self.y + self.vy * dt, self.z + self.vz * dt)

    @property
    def velocity(self) -> Vec3:
        return (self.vx, self.vy, self.vz)


def first_crossing(g0: float, m0: float, g1: float, m1: float) -> float:
    """First s in [0, 1] where the cubic Hermite gap g(s) reaches 0, given g0 < 0 <= g1.

    g is the penetration z - (z_G - gear_height) over one step; m0, m1 are its slopes in units of
    the step (dt * (v_z - v_deck_z) at either end). The Hermite cubic reproduces the RK4 trajectory
    to third order, far better than a straight line when the step ends with the vehicle decelerating.
    Returns 0 when already touching at the start.
    """
    if g0 >= 0.0:
        return 0.0

    def g(s: float) -> float:
        s2 = s * s
        s3 = s2 * s
        return (
            (2.0 * s3 - 3.0 * s2 + 1.0) * g0
            + (s3 - 2.0 * s2 + s) * m0
            + (-2.0 * s3 + 3.0 * s2) * g1
            + (s3 - s2) * m1
        )

    # The cubic can touch zero before its end point: bracket the first sign change, then bisect.
    lo, hi = 0.0, 1.0
    n = 8
    for i in range(1, n + 1):
        s = i / n
        if g(s) >= 0.0:
            lo, hi = (i - 1) / n, s
            break
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if g(mid) >= 0.0:
            hi = mid
        else:
            lo = mid
    return hi
