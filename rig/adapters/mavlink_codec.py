"""MAVLink <-> rig conversions, without MAVLink I/O: frames, units, flow, clocks.

Frames. MAVLink attitudes (ATTITUDE, ATTITUDE_QUATERNION, SET_ATTITUDE_TARGET.q) rotate body FRD
into the autopilot's local NED, quaternions in (w, x, y, z) order; the rig's world frame is taken to
be that NED frame (world x = north), its quaternions are (x, y, z, w). IMU messages are in body FRD
with the accelerometer reading the specific force (z = -g at rest), as the rig's Imu.

Optical flow (OPTICAL_FLOW_RAD, PX4Flow convention, sensor axes = body FRD rotated by the mount yaw):
integrated_x is the flow about the sensor x axis over integration_time_us: a right-handed rotation
about x gives positive flow, a translation along +y negative flow; integrated_y: rotation about +y
positive, translation along +x positive. integrated_*gyro are the rotations over the same interval.
So, for a distance d along the sensor axis to the surface and v the velocity relative to it,

    (integrated_x - integrated_xgyro) / dt = -v_y / d,    (integrated_y - integrated_ygyro) / dt = +v_x / d

(the derotated flow). The rig's flow is w = v_rel / h in world NED with h the height above the
(horizontal) deck, so with R33 = cos(tilt) = h / d the body components are w_body_xy = (v_xy / d) / R33:
the horizontal flow needs only the attitude, not the distance. The vertical component w_z = -hdot / h
(eq 23) cannot be seen by a 2D flow sensor: it comes from the rate of the range readings
(OPTICAL_FLOW_RAD.distance, DISTANCE_SENSOR facing down) over a short window; without range it is
set to 0 and the sample is STATUS_DEGRADED. w_body_z follows from w_z and the attitude.

Time. Autopilot and sensor stamps are time since their boot (or Unix time when large, as the
messages allow); ClockMap maps each remote clock onto Unix time with the smallest observed
(arrival - remote) offset, so a mapped stamp is never later than its arrival.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

from protocol import frames

G0 = 9.80665  # m/s^2 per g (SCALED_IMU milli-g)
PX4_MAIN_MODE_OFFBOARD = 6
ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED
CUSTOM_MODE_FLAG = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
# SET_ATTITUDE_TARGET.type_mask: ignore the three body rates, use attitude and thrust.
TYPE_MASK_ATTITUDE_THRUST = 1 | 2 | 4
UNIX_US_MIN = 10**15  # time_usec above this is Unix time (after 2001), below it time since boot

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


# ------------------------------------------------------------------ attitudes
def wxyz_to_xyzw(q: tuple[float, ...] | list[float]) -> Quat:
    return (float(q[1]), float(q[2]), float(q[3]), float(q[0]))


def xyzw_to_wxyz(q: tuple[float, ...] | list[float]) -> Quat:
    return (float(q[3]), float(q[0]), float(q[1]), float(q[2]))


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> Quat:
    """ATTITUDE (ZYX intrinsic: yaw, then pitch, then roll) as a rig quaternion (x, y, z, w)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


def yaw_of(q: Quat) -> float:
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def normalized(q: Quat) -> Quat:
    n = math.sqrt(sum(c * c for c in q))
    if not n > 0:
        raise ValueError("zero quaternion")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


# ------------------------------------------------------------------ IMU
def scaled_imu(xacc: int, yacc: int, zacc: int, xgyro: int, ygyro: int, zgyro: int) -> tuple[Vec3, Vec3]:
    """SCALED_IMU (mG, mrad/s) -> (gyro rad/s, accel m/s^2)."""
    return ((xgyro / 1e3, ygyro / 1e3, zgyro / 1e3), (xacc * G0 / 1e3, yacc * G0 / 1e3, zacc * G0 / 1e3))


# ------------------------------------------------------------------ set-points
def attitude_target(u: Vec3, thrust: float, attitude: Quat, max_thrust: float,
                    yaw_hold: float | None) -> tuple[Quat, float]:
    """rig/control/thrust -> SET_ATTITUDE_TARGET (q in w, x, y, z; thrust normalised to 0..1).

    yaw_hold: rebuild R_d from u (eq 5: u = T R_d e3) with this heading instead of the controller's
    (the thrust direction is unchanged); None keeps the controller's attitude."""
    if not max_thrust > 0:
        raise ValueError("max_thrust must be > 0")
    q = frames.thrust_to_attitude(u, yaw_hold)[1] if yaw_hold is not None else normalized(attitude)
    return xyzw_to_wxyz(q), min(max(thrust / max_thrust, 0.0), 1.0)


# ------------------------------------------------------------------ PX4 modes
def px4_main_mode(custom_mode: int) -> int:
    return (int(custom_mode) >> 16) & 0xFF


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    return (main_mode << 16) | (sub_mode << 24)


def is_armed(base_mode: int) -> bool:
    return bool(int(base_mode) & ARMED_FLAG)


def is_offboard(base_mode: int, custom_mode: int) -> bool:
    return bool(int(base_mode) & CUSTOM_MODE_FLAG) and px4_main_mode(custom_mode) == PX4_MAIN_MODE_OFFBOARD


# ------------------------------------------------------------------ flow
@dataclass(frozen=True)
class FlowRad:
    """The fields of OPTICAL_FLOW_RAD that the conversion uses."""

    integration_time_us: int
    integrated_x: float
    integrated_y: float
    integrated_xgyro: float
    integrated_ygyro: float
    quality: int
    distance: float  # (m) < 0: unknown


def derotated_velocity_over_distance(f: FlowRad, mount_yaw: float = 0.0) -> Vec3 | None:
    """(v_x / d, v_y / d, 0) in body FRD from the derotated flow; None when the interval is empty."""
    if f.integration_time_us <= 0:
        return None
    dt = f.integration_time_us * 1e-6
    tx = (f.integrated_x - f.integrated_xgyro) / dt  # = -v_y / d   (sensor frame)
    ty = (f.integrated_y - f.integrated_ygyro) / dt  # = +v_x / d
    sx, sy = ty, -tx
    c, s = math.cos(mount_yaw), math.sin(mount_yaw)
    return (c * sx - s * sy, s * sx + c * sy, 0.0)


def world_flow(v_over_d: Vec3, attitude: Quat, w_z: float | None) -> tuple[Vec3, Vec3] | None:
    """(w world NED, w body FRD) from the body-frame v/d, the attitude and w_z = -hdot/h (None: 0).

    None when the sensor looks too far from the vertical (cos tilt < 0.3) for h = d cos(tilt)."""
    r = frames.quaternion_to_rotation(attitude)
    c = r[2][2]
    if c < 0.3:
        return None
    bx, by = v_over_d[0] / c, v_over_d[1] / c
    a_z = 0.0 if w_z is None else w_z
    bz = (a_z - r[2][0] * bx - r[2][1] * by) / c
    w = tuple(r[i][0] * bx + r[i][1] * by + r[i][2] * bz for i in range(3))
    return (w[0], w[1], w[2]), (bx, by, bz)


def touchdown_velocity(history: Sequence[tuple[float, Vec3, float]], now: float, settle: float = 0.03,
                       before: float = 0.5) -> Vec3:
    """The relative velocity of a touchdown that a land detector reports late: the fastest descent
    (largest z of w h) in the `before` seconds up to the first flow sample at the height the vehicle
    settled at (within `settle` m) after the last one above it. `history` holds (t, w h, h) in time
    order, stamped on the autopilot's clock mapped to the rig's, so the delay of the report itself does
    not matter (PX4's land detector takes 0.3-2 s, more on a busy link). Without a sample above the
    settled height, the last `before` seconds before `now`; without any sample, zero."""
    if not history:
        return (0.0, 0.0, 0.0)
    floor = history[-1][2]
    i = next((k for k in range(len(history) - 1, -1, -1) if history[k][2] > floor + settle), None)
    end = now if i is None else history[min(i + 1, len(history) - 1)][0]
    recent = [v for t, v, _ in history if end - before <= t <= end]
    return max(recent, key=lambda x: x[2]) if recent else (0.0, 0.0, 0.0)


@dataclass
class RangeRate:
    """Height h = d cos(tilt) and its rate from the recent range readings (least squares over a window)."""

    window: float = 0.2  # s
    samples: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=256))

    def add(self, t: float, h: float) -> None:
        if self.samples and t <= self.samples[-1][0]:
            return  # duplicate or out of order
        self.samples.append((t, h))
        while self.samples and self.samples[0][0] < t - self.window:
            self.samples.popleft()

    def estimate(self, now: float | None = None, max_age: float = 0.3) -> tuple[float, float] | None:
        """(h, hdot) at the newest reading; None with fewer than 5 readings spanning half the
        window, or when the newest is older than max_age at `now`."""
        if len(self.samples) < 5:
            return None
        t0, t1 = self.samples[0][0], self.samples[-1][0]
        if t1 - t0 < self.window / 2 or (now is not None and now - t1 > max_age):
            return None
        n = len(self.samples)
        mt = sum(t for t, _ in self.samples) / n
        mh = sum(h for _, h in self.samples) / n
        stt = sum((t - mt) ** 2 for t, _ in self.samples)
        slope = sum((t - mt) * (h - mh) for t, h in self.samples) / stt
        return mh + slope * (t1 - mt), slope


# ------------------------------------------------------------------ clocks
@dataclass
class ClockMap:
    """Remote clock (ns since boot) -> Unix ns: remote + the smallest (arrival - remote) seen, allowed
    to grow by `drift` (s/s) between samples so that a slower remote clock is followed; a jump back
    by more than a second (reboot) resets it."""

    drift: float = 2e-4
    _offset: int | None = None
    _at: int = 0
    _last_remote: int = 0

    def to_unix(self, remote_ns: int, arrival_ns: int) -> int:
        if remote_ns >= UNIX_US_MIN * 1000:
            return remote_ns  # already Unix time
        sample = arrival_ns - remote_ns
        if self._offset is None or remote_ns < self._last_remote - 10**9:
            self._offset, self._at = sample, arrival_ns
        else:
            allowed = self._offset + round(self.drift * (arrival_ns - self._at))
            if sample <= allowed:
                self._offset, self._at = sample, arrival_ns
            else:
                self._offset, self._at = allowed, arrival_ns
        self._last_remote = remote_ns
        return remote_ns + self._offset
