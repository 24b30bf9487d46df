"""Velocity estimate that keeps working without flow: the IMU's acceleration fused with the flow.

    y = w h_est                  velocity relative to the deck (m/s, world NED): w h = v - v_G (eq 7, 23),
                                 h_est = γ h0 of eq 35
    a = R f + g e3               acceleration (m/s^2, world NED) from the IMU's specific force f (body
                                 FRD) and orientation R (body FRD -> world NED), protocol/frames.py

Three states per axis (a complementary filter):

    v  velocity: the flow's relative velocity at low frequency, the IMU's at high frequency, i.e. the
       inertial velocity less the deck's mean motion. The failsafe flies on it.
    b  accelerometer bias (world frame), learned while the flow is healthy.
    r  relative velocity: the IMU between flow samples, pulled to each sample. The spike gate
       predicts the next sample from it, and a flow gap is bridged with it (eq 34 keeps running).

Between samples: v' = a - b, r' = a - b. At a flow sample with stamp s and Δt since the previous one:

    e = y - v(s);  v += L1 Δt e;  b -= L2 Δt e         (error dynamics s^2 + L1 s + L2)
    r += K_r (y - r(s))

The deck moves: the default sea state (0.1 m at 0.3 Hz) gives the flow a relative velocity of up to
0.19 m/s at 1.9 rad/s that the IMU does not see. With L1 = 0.35 1/s and L2 = 0.025 1/s^2 (poles at
0.10 and 0.25 1/s) that motion reaches v attenuated to 18 % (0.035 m/s) and b to 0.0025 m/s^2, so a
bias learnt over a moving deck integrates to only 0.03 m/s over a 12 s failsafe descent.

The first sample sets v = r = y (plus what the IMU saw since its stamp); its error (the deck's
velocity at that instant, up to 0.19 m/s) decays at L1, and b is learnt only from 3 / L1 (8.6 s)
after it, so that this start is not taken for a bias (0.01 m/s^2 otherwise, 0.12 m/s after 12 s).
Until then a real bias b0 shows as an error b0 / L1 in v. b is also learnt on an axis only while
|y| < 0.3 m/s (hover, a slow descent): y carries h_est's relative error, which a fast descent
would turn into a lasting velocity error, taken for a bias.

v(s) and r(s) are the states at the flow's exposure time s (a short history), so a flow sample that
arrives late is compared with the state it describes; the correction applies from s on.

Without an IMU the controller feeds the thrust model a = g e3 + (Δ - u) / m instead (propagate).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from protocol.schema_fields import schema_field
from services.controller.hover import Vec3, vec3

DECK_TIME = 0.5  # (s) a gap forgets the deck's velocity (r - v) with this time constant
BIAS_SPEED = 0.3  # (m/s) b is learnt on an axis only while |y| is below this


def _time(entry: tuple[float, Vec3, Vec3]) -> float:
    return entry[0]


@dataclass(frozen=True)
class VelocityConfig:
    velocity_gain: float = schema_field("controller.estimator", 0.35)  # (1/s) L1
    bias_gain: float = schema_field("controller.estimator", 0.025)  # (1/s^2) L2
    relative_gain: float = 0.5  # (1) K_r
    max_bias: float = 1.0  # (m/s^2) |b| per axis
    history: float = 1.0  # (s) states kept for late flow samples

    def __post_init__(self) -> None:
        for name in ("velocity_gain", "bias_gain", "max_bias", "history"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not 0.0 < self.relative_gain <= 1.0:
            raise ValueError(f"relative_gain must be in (0, 1], got {self.relative_gain!r}")


def world_acceleration(specific_force: Sequence[float], orientation: Sequence[float], gravity: float) -> Vec3:
    """a = R f + g e3 (m/s^2, world NED) from an accelerometer reading f (body FRD) and the
    orientation quaternion (x, y, z, w), body -> world."""
    fx, fy, fz = vec3(specific_force)
    x, y, z, w = (float(c) for c in orientation)
    return (
        (1 - 2 * (y * y + z * z)) * fx + 2 * (x * y - z * w) * fy + 2 * (x * z + y * w) * fz,
        2 * (x * y + z * w) * fx + (1 - 2 * (x * x + z * z)) * fy + 2 * (y * z - x * w) * fz,
        2 * (x * z - y * w) * fx + 2 * (y * z + x * w) * fy + (1 - 2 * (x * x + y * y)) * fz + gravity,
    )


class VelocityEstimator:
    """The filter of the module doc. Times are seconds on the controller's clock (flow stamps)."""

    def __init__(self, config: VelocityConfig | None = None) -> None:
        self.config = config if config is not None else VelocityConfig()
        self._t: float | None = None  # time of the state
        self._v = [0.0, 0.0, 0.0]
        self._b = [0.0, 0.0, 0.0]
        self._r = [0.0, 0.0, 0.0]
        self._a: Vec3 = (0.0, 0.0, 0.0)  # acceleration of the last propagation, held for later times
        # (t, v, r) after each propagation, for flow samples stamped in the past
        self._hist: deque[tuple[float, Vec3, Vec3]] = deque()
        self._last_y: float | None = None  # stamp of the last correction
        self._started = False
        self._t_start = 0.0  # stamp of the first sample

    # -- state -----------------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        """A flow sample has set the velocity (before that v = r = 0, the vehicle at rest)."""
        return self._started

    @property
    def time(self) -> float | None:
        return self._t

    @property
    def velocity(self) -> Vec3:
        """v (m/s, world NED)."""
        return (self._v[0], self._v[1], self._v[2])

    @property
    def relative(self) -> Vec3:
        """r (m/s, world NED): velocity relative to the deck."""
        return (self._r[0], self._r[1], self._r[2])

    @property
    def bias(self) -> Vec3:
        """b (m/s^2, world NED)."""
        return (self._b[0], self._b[1], self._b[2])

    def velocity_at(self, t: float) -> Vec3:
        """v at time t: from the history, or extrapolated on the held acceleration (up to 0.25 s)."""
        return self._at(t)[0]

    def relative_at(self, stamp: float) -> Vec3:
        """r at an earlier time (linear between stored states; the current r for later times)."""
        return self._at(stamp)[1]

    def coasting_relative(self, t: float) -> Vec3:
        """Relative velocity to bridge a flow gap with: r, its deck part r - v fading out (DECK_TIME)
        since the last flow sample (the deck's motion is not observed any more, its mean is 0)."""
        v, r = self._at(t)
        if self._last_y is None:
            return r
        f = math.exp(-max(0.0, t - self._last_y) / DECK_TIME)
        return (v[0] + (r[0] - v[0]) * f, v[1] + (r[1] - v[1]) * f, v[2] + (r[2] - v[2]) * f)

    def displacement(self, t0: float, t1: float, coasting: bool = True) -> Vec3:
        """∫ coasting_relative dτ (coasting) or ∫ r dτ from t0 to t1 (m, world NED), trapezoid over the
        stored states (exact for the acceleration held beyond the last one)."""
        if t1 <= t0:
            return (0.0, 0.0, 0.0)
        points = [(t0, *self._at(t0))]
        h = self._hist  # in time order: the stored states strictly between t0 and t1 by bisection
        points += itertools.islice(h, bisect.bisect_right(h, t0, key=_time), bisect.bisect_left(h, t1, key=_time))
        points.append((t1, *self._at(t1)))
        out = [0.0, 0.0, 0.0]
        prev: Vec3 | None = None
        t_prev = t0
        for t, v, r in points:
            f = 1.0 if self._last_y is None or not coasting else math.exp(-max(0.0, t - self._last_y) / DECK_TIME)
            cur = (v[0] + (r[0] - v[0]) * f, v[1] + (r[1] - v[1]) * f, v[2] + (r[2] - v[2]) * f)
            if prev is not None:
                for i in range(3):
                    out[i] += 0.5 * (prev[i] + cur[i]) * (t - t_prev)
            prev, t_prev = cur, t
        return (out[0], out[1], out[2])

    # -- inputs ----------------------------------------------------------------------------------
    def propagate(self, t: float, accel: Sequence[float]) -> None:
        """Integrate v' = r' = a - b up to t with the acceleration a (m/s^2, world NED) held from the
        previous time (an IMU sample, or the thrust model). Older times are ignored. a is also held
        beyond t: a flow sample stamped later is compared with the state extrapolated on it."""
        a = vec3(accel)
        self._a = a
        if self._t is None:
            self._t = t
            self._store()
            return
        dt = t - self._t
        if dt <= 0.0:
            return
        for i in range(3):
            d = (a[i] - self._b[i]) * dt
            self._v[i] += d
            self._r[i] += d
        self._t = t
        self._store()

    def correct(self, stamp: float, y: Sequence[float]) -> None:
        """Fuse the flow's relative velocity y = w h_est (m/s, world NED) measured at `stamp`."""
        y3 = vec3(y)
        c = self.config
        if not self._started:  # y at the stamp, plus what the IMU saw since
            v_s = self._at(stamp)[0]
            since = [self._v[i] - v_s[i] for i in range(3)]
            self._started = True
            self._t_start = stamp
            self._v = [y3[i] + since[i] for i in range(3)]
            self._r = list(self._v)
            self._last_y = stamp
            self._hist.clear()
            if self._t is not None:
                self._store()
            return
        v_s, r_s = self._at(stamp)
        last = self._last_y if self._last_y is not None else stamp
        dt = min(max(stamp - last, 0.0), 0.1)  # a gap does not make one sample weigh more
        learn = stamp - self._t_start >= 3.0 / c.velocity_gain
        dv = [c.velocity_gain * dt * (y3[i] - v_s[i]) for i in range(3)]
        dr = [c.relative_gain * (y3[i] - r_s[i]) for i in range(3)]
        for i in range(3):
            self._v[i] += dv[i]
            self._r[i] += dr[i]
            if learn and abs(y3[i]) < BIAS_SPEED:
                b = self._b[i] - c.bias_gain * dt * (y3[i] - v_s[i])
                self._b[i] = min(max(b, -c.max_bias), c.max_bias)
        self._shift(stamp, dv, dr)
        self._last_y = max(stamp, last)

    def hold_acceleration(self, accel: Sequence[float]) -> None:
        """The acceleration from now on (the thrust model's, for the command just sent)."""
        self._a = vec3(accel)

    def anchor_relative(self, stamp: float, y: Sequence[float]) -> None:
        """Set r to y at `stamp`, leaving v and b alone (a flow sample that is not fused yet, e.g. while
        the failsafe checks that the flow is back)."""
        y3 = vec3(y)
        if not self._started:
            self.correct(stamp, y3)
            return
        r_s = self._at(stamp)[1]
        dr = [y3[i] - r_s[i] for i in range(3)]
        for i in range(3):
            self._r[i] += dr[i]
        self._shift(stamp, [0.0, 0.0, 0.0], dr)

    def reset(self) -> None:
        self.__init__(self.config)  # type: ignore[misc]  # (a reset is a fresh start with the same config)

    # -- internals -------------------------------------------------------------------------------
    def _store(self) -> None:
        assert self._t is not None
        self._hist.append((self._t, self.velocity, self.relative))
        horizon = self._t - self.config.history
        while len(self._hist) > 2 and self._hist[0][0] < horizon:
            self._hist.popleft()

    def _at(self, stamp: float) -> tuple[Vec3, Vec3]:
        """(v, r) at `stamp` from the history (the current state when it is newer, the oldest stored
        one when it is older than the history)."""
        h = self._hist
        if not h or stamp >= h[-1][0]:
            if self._t is None or stamp <= self._t:
                return self.velocity, self.relative
            dt = min(stamp - self._t, 0.25)
            d = [(self._a[i] - self._b[i]) * dt for i in range(3)]
            return ((self._v[0] + d[0], self._v[1] + d[1], self._v[2] + d[2]),
                    (self._r[0] + d[0], self._r[1] + d[1], self._r[2] + d[2]))
        if stamp <= h[0][0]:
            return h[0][1], h[0][2]
        for k in range(len(h) - 1, 0, -1):
            t0, v0, r0 = h[k - 1]
            if t0 <= stamp:
                t1, v1, r1 = h[k]
                f = (stamp - t0) / (t1 - t0) if t1 > t0 else 1.0
                return (tuple(a + (b - a) * f for a, b in zip(v0, v1, strict=True)),  # type: ignore[return-value]  # (3-vectors in, 3-vectors out)
                        tuple(a + (b - a) * f for a, b in zip(r0, r1, strict=True)))
        return h[0][1], h[0][2]

    def _shift(self, stamp: float, dv: Sequence[float], dr: Sequence[float]) -> None:
        """Apply a correction to the stored states from `stamp` on, so that a later sample stamped
        before now is compared with corrected states."""
        h = self._hist
        for k in range(len(h) - 1, -1, -1):
            t, v, r = h[k]
            if t < stamp:
                break
            h[k] = (t, (v[0] + dv[0], v[1] + dv[1], v[2] + dv[2]), (r[0] + dr[0], r[1] + dr[1], r[2] + dr[2]))
