"""A scripted PX4-like autopilot with a PX4Flow-like flow sensor, on a real pymavlink connection.

It plays the flight-controller side of the MAVLink bridge (rig.adapters.mavlink) in the tests:

- streams only what the bridge asks for with SET_MESSAGE_INTERVAL (HIGHRES_IMU, ATTITUDE_QUATERNION,
  OPTICAL_FLOW_RAD from a second component with its own boot clock, DISTANCE_SENSOR in cm,
  EXTENDED_SYS_STATE), HEARTBEAT at 2 Hz as a PX4 quadrotor;
- applies PX4's offboard rules: DO_SET_MODE(offboard) is accepted only when armed and after more
  than 1 s of set-points at > 2 Hz, offboard is left (to POSCTL) after 0.5 s without a set-point;
- either holds a fixed kinematic state (`Kinematic`: attitude, body rates, velocity; the height
  changes with the velocity) or flies eq 5 with the attitude set-point tracked by a first-order
  inner loop (`dynamics`), on flat ground at z = 0, disarming 0.3 s after touchdown;
- checks every field of every message it receives from the bridge and records what is wrong in
  `violations`.

Flow: PX4Flow convention (MAVLink OPTICAL_FLOW_RAD): integrated_x accumulates the rotation about x
minus v_y / d, integrated_y the rotation about y plus v_x / d, d the range along the sensor axis.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from protocol import frames

mavutil.set_dialect("common")
ML = mavutil.mavlink
POSCTL, OFFBOARD = 3, 6
FLOW_COMPONENT = 100
FLOW_CLOCK_LEAD_S = 3.0  # the flow sensor booted this long before the autopilot
GRAVITY = 9.81


@dataclass(frozen=True)
class Kinematic:
    roll: float = math.radians(5.0)
    pitch: float = math.radians(-3.0)
    yaw: float = math.radians(30.0)
    omega: tuple[float, float, float] = (0.2, -0.1, 0.05)  # reported body rates (rad/s)
    velocity: tuple[float, float, float] = (0.3, -0.2, 0.1)  # world NED (m/s); +z: descending
    accel: tuple[float, float, float] = (0.1, -0.2, -9.7)  # reported specific force (m/s^2)


def quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def slerp(q0: tuple[float, ...], q1: tuple[float, ...], u: float) -> tuple[float, float, float, float]:
    dot = sum(a * b for a, b in zip(q0, q1, strict=True))
    if dot < 0:
        q1, dot = tuple(-c for c in q1), -dot
    q = tuple(a + u * (b - a) for a, b in zip(q0, q1, strict=True)) if dot > 0.9995 else None
    if q is None:
        th = math.acos(min(dot, 1.0))
        s0, s1 = math.sin((1 - u) * th) / math.sin(th), math.sin(u * th) / math.sin(th)
        q = tuple(s0 * a + s1 * b for a, b in zip(q0, q1, strict=True))
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def euler_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Built independently of the bridge: q = q_z(yaw) q_y(pitch) q_x(roll), (x, y, z, w)."""
    qz = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    qy = (0.0, math.sin(pitch / 2), 0.0, math.cos(pitch / 2))
    qx = (math.sin(roll / 2), 0.0, 0.0, math.cos(roll / 2))
    return quat_mul(quat_mul(qz, qy), qx)


def mat_vec(r: tuple[tuple[float, ...], ...], v: tuple[float, ...]) -> tuple[float, float, float]:
    return tuple(sum(r[i][j] * v[j] for j in range(3)) for i in range(3))  # type: ignore[return-value]


def mat_t_vec(r: tuple[tuple[float, ...], ...], v: tuple[float, ...]) -> tuple[float, float, float]:
    return tuple(sum(r[j][i] * v[j] for j in range(3)) for i in range(3))  # type: ignore[return-value]


@dataclass
class Setpoint:
    arrival: float  # time.monotonic()
    time_boot_ms: int
    q: tuple[float, float, float, float]  # w, x, y, z as received
    thrust: float
    mode: int  # the peer's mode when it arrived


@dataclass
class FlowTruth:
    time_usec: int  # flow sensor clock
    unix_ns: int  # the same instant on the Unix clock
    w: tuple[float, float, float]  # true (v - v_deck) / h, world NED
    integration_us: int


class ScriptedAutopilot(threading.Thread):
    def __init__(self, url: str, *, kinematic: Kinematic | None = None, height: float = 1.5, mass: float = 0.85,
                 max_thrust: float = 20.0, gear: float = 0.05, armed: bool = True, bridge_component: int = 191,
                 rates: dict[str, float] | None = None) -> None:
        super().__init__(daemon=True, name="scripted-autopilot")
        self.conn = mavutil.mavlink_connection(url, source_system=1, source_component=1)
        self.kin = kinematic
        self.mass, self.max_thrust, self.gear = mass, max_thrust, gear
        self.bridge_component = bridge_component
        self.expected_rates = rates or {}
        self.lock = threading.Condition()
        self.stop_event = threading.Event()
        self.t0 = time.monotonic()
        self.unix_at_t0 = time.time_ns() - round((time.monotonic() - self.t0) * 1e9)
        # vehicle
        yaw = kinematic.yaw if kinematic else math.radians(20.0)
        self.q = euler_quat(kinematic.roll, kinematic.pitch, yaw) if kinematic else euler_quat(0.0, 0.0, yaw)
        self.p = [0.0, 0.0, -height]
        self.v = [0.0, 0.0, 0.0]
        self.omega = (0.0, 0.0, 0.0)
        self.specific_force = (0.0, 0.0, -GRAVITY)
        self.armed = armed
        self.mode = POSCTL
        self.on_ground = False
        self.landed_at: float | None = None
        self.disarmed_at: float | None = None
        self.touchdown_velocity: tuple[float, float, float] | None = None  # at the first contact
        self.contacts = 0  # ground contacts: more than one is a hop
        self.rebound_height = 0.0  # highest point above the gear after the first contact (m)
        self.max_height = height
        # what the bridge did
        self.intervals: dict[int, float] = {}  # msg id -> interval (s)
        self.setpoints: list[Setpoint] = []
        self.bridge_heartbeats = 0
        self.commands: list[tuple[float, int, tuple[float, ...]]] = []
        self.violations: list[str] = []
        self.offboard_entries: list[float] = []
        self.offboard_losses: list[float] = []
        self.flow_truth: list[FlowTruth] = []
        self.heartbeats_on = True
        self.last_heartbeat_sent = 0.0
        self._next: dict[str, float] = {}
        self._flow_acc = [0.0] * 5  # integrated x, y, xgyro, ygyro, zgyro
        self._flow_start_us = 0

    # ------------------------------------------------------------ clocks
    def boot_s(self, now: float) -> float:
        return now - self.t0

    def unix_ns(self, boot_s: float) -> int:
        return self.unix_at_t0 + round(boot_s * 1e9)

    # ------------------------------------------------------------ test controls
    def set_mode(self, mode: int) -> None:
        with self.lock:
            self.mode = mode

    def set_armed(self, armed: bool) -> None:
        with self.lock:
            self.armed = armed

    def heartbeats(self, on: bool) -> float:
        with self.lock:
            self.heartbeats_on = on
            return self.last_heartbeat_sent

    def wait_for(self, predicate: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        with self.lock:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout} s waiting for {what}; violations "
                                         f"{self.violations}")
                self.lock.wait(min(left, 0.05))

    def close(self) -> None:
        self.stop_event.set()
        self.join(2.0)
        self.conn.close()

    # ------------------------------------------------------------ loop
    def run(self) -> None:
        dt = 0.0025
        next_t = time.monotonic()
        last = next_t
        while not self.stop_event.is_set():
            now = time.monotonic()
            while True:
                msg = self.conn.recv_msg()
                if msg is None:
                    break
                with self.lock:
                    self._receive(msg, now)
                    self.lock.notify_all()
            with self.lock:
                self._step(now - last, now)
                self._send(now)
                self.lock.notify_all()
            last = now
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # pacing of the simulated autopilot's own loop
            else:
                next_t = time.monotonic()

    def _violation(self, text: str) -> None:
        if len(self.violations) < 50:
            self.violations.append(text)

    # ------------------------------------------------------------ receive and check
    def _receive(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._violation(f"bad data {msg}")
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src != (1, self.bridge_component):
            self._violation(f"{kind} from {src}, expected (1, {self.bridge_component})")
        if kind == "HEARTBEAT":
            self.bridge_heartbeats += 1
            want = (ML.MAV_TYPE_ONBOARD_CONTROLLER, ML.MAV_AUTOPILOT_INVALID, 0, 0, ML.MAV_STATE_ACTIVE)
            got = (msg.type, msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status)
            if got != want:
                self._violation(f"heartbeat fields {got} != {want}")
        elif kind == "SET_ATTITUDE_TARGET":
            self._on_setpoint(msg, now)
        elif kind == "COMMAND_LONG":
            self._on_command(msg, now)
        else:
            self._violation(f"unexpected {kind}")

    def _on_setpoint(self, msg: Any, now: float) -> None:
        q = tuple(msg.q)
        if (msg.target_system, msg.target_component) != (1, 1):
            self._violation(f"set-point for {msg.target_system}/{msg.target_component}")
        if msg.type_mask != 7:
            self._violation(f"type_mask {msg.type_mask} != 7 (ignore body rates, use attitude and thrust)")
        if abs(math.sqrt(sum(c * c for c in q)) - 1.0) > 1e-5:
            self._violation(f"non-unit quaternion {q}")
        if (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate) != (0.0, 0.0, 0.0):
            self._violation("body rates not zero")
        if not 0.0 <= msg.thrust <= 1.0:
            self._violation(f"thrust {msg.thrust} outside 0..1")
        if self.setpoints and msg.time_boot_ms < self.setpoints[-1].time_boot_ms:
            self._violation("time_boot_ms went backwards")
        self.setpoints.append(Setpoint(now, msg.time_boot_ms, q, msg.thrust, self.mode))

    def _stream_ok(self, now: float) -> bool:
        """More than 1 s of set-points with no gap above 0.5 s (> 2 Hz), the last one fresh."""
        sp = [s.arrival for s in self.setpoints if s.arrival > now - 5.0]
        if not sp or now - sp[-1] > 0.5:
            return False
        start = sp[-1]
        for a, b in zip(reversed(sp[:-1]), reversed(sp[1:]), strict=True):
            if b - a > 0.5:
                break
            start = a
        return sp[-1] - start > 1.0

    def _on_command(self, msg: Any, now: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self.commands.append((now, msg.command, params))
        if (msg.target_system, msg.target_component) != (1, 1):
            self._violation(f"command {msg.command} for {msg.target_system}/{msg.target_component}")
        result = ML.MAV_RESULT_ACCEPTED
        if msg.command == ML.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(msg.param1), msg.param2
            name = ML.mavlink_map[msg_id].msgname if msg_id in ML.mavlink_map else str(msg_id)
            want = self.expected_rates.get(name)
            if want is None or abs(interval_us - 1e6 / want) > 1.0 or params[2:] != (0.0,) * 5:
                self._violation(f"SET_MESSAGE_INTERVAL {name} {params}, expected {want} Hz")
            self.intervals[msg_id] = interval_us / 1e6
        elif msg.command == ML.MAV_CMD_DO_SET_MODE:
            if params != (1.0, float(OFFBOARD), 0.0, 0.0, 0.0, 0.0, 0.0):
                self._violation(f"DO_SET_MODE params {params}")
                result = ML.MAV_RESULT_DENIED
            elif not self._stream_ok(now):
                self._violation("offboard requested without > 1 s of set-points at > 2 Hz")
                result = ML.MAV_RESULT_TEMPORARILY_REJECTED
            elif not self.armed:
                result = ML.MAV_RESULT_TEMPORARILY_REJECTED
            else:
                if self.mode != OFFBOARD:
                    self.offboard_entries.append(now)
                self.mode = OFFBOARD
        elif msg.command == ML.MAV_CMD_COMPONENT_ARM_DISARM:
            if params[0] != 1.0:
                self._violation(f"arm/disarm params {params}")
            self.armed = True
        else:
            self._violation(f"unexpected command {msg.command}")
            result = ML.MAV_RESULT_UNSUPPORTED
        self.conn.mav.command_ack_send(msg.command, result)

    # ------------------------------------------------------------ vehicle
    def _step(self, dt: float, now: float) -> None:
        if dt <= 0:
            return
        if self.mode == OFFBOARD and self.setpoints and now - self.setpoints[-1].arrival > 0.5:
            self.mode = POSCTL  # offboard loss (COM_OF_LOSS_T = 0.5 s): hold
            self.offboard_losses.append(now)
        if self.kin is not None:
            self._kinematic(dt)
        else:
            self._dynamics(dt, now)
        h = -self.p[2]
        r = frames.quaternion_to_rotation(self.q)
        d = h / r[2][2]
        vb = mat_t_vec(r, self.v)
        om = self.omega
        acc = self._flow_acc
        acc[0] += (om[0] - vb[1] / d) * dt
        acc[1] += (om[1] + vb[0] / d) * dt
        acc[2] += om[0] * dt
        acc[3] += om[1] * dt
        acc[4] += om[2] * dt

    def _kinematic(self, dt: float) -> None:
        k = self.kin
        assert k is not None
        self.omega = k.omega
        self.specific_force = k.accel
        self.v = list(k.velocity)
        if -self.p[2] - self.v[2] * dt <= self.gear:  # a long test (a slow machine): it sits on the ground,
            self.v[2] = 0.0  # the range stays positive
        self.p = [self.p[i] + self.v[i] * dt for i in range(3)]

    def _dynamics(self, dt: float, now: float) -> None:
        r = frames.quaternion_to_rotation(self.q)
        yaw = math.atan2(r[1][0], r[0][0])
        thrust = self.mass * GRAVITY
        if self.mode == OFFBOARD and self.armed and self.setpoints:
            sp = self.setpoints[-1]
            q_d = (sp.q[1], sp.q[2], sp.q[3], sp.q[0])
            thrust = sp.thrust * self.max_thrust
        else:
            q_d = euler_quat(0.0, 0.0, yaw)
        if not self.armed:
            thrust = 0.0
        q_new = slerp(self.q, q_d, 1.0 - math.exp(-dt / 0.04))  # inner attitude loop
        dq = quat_mul((-self.q[0], -self.q[1], -self.q[2], self.q[3]), q_new)
        s = 2.0 if dq[3] >= 0 else -2.0
        self.omega = (s * dq[0] / dt, s * dq[1] / dt, s * dq[2] / dt)
        self.q = q_new
        r = frames.quaternion_to_rotation(self.q)
        if self.mode != OFFBOARD and not self.on_ground:
            self.v = [0.0, 0.0, 0.0]  # position hold until the rig takes over
            a = (0.0, 0.0, 0.0)
        else:
            b3 = (r[0][2], r[1][2], r[2][2])
            a = tuple(-thrust / self.mass * b3[i] + (GRAVITY if i == 2 else 0.0) for i in range(3))
            if self.on_ground and a[2] >= 0:
                a = (0.0, 0.0, 0.0)
                self.v = [0.0, 0.0, 0.0]
            else:
                self.on_ground = False
                self.v = [self.v[i] + a[i] * dt for i in range(3)]
                self.p = [self.p[i] + self.v[i] * dt for i in range(3)]
        self.max_height = max(self.max_height, -self.p[2])
        if self.touchdown_velocity is not None:
            self.rebound_height = max(self.rebound_height, -self.p[2] - self.gear)
        if not self.on_ground and -self.p[2] <= self.gear and self.v[2] >= 0:
            self.on_ground, self.landed_at = True, now
            self.contacts += 1
            if self.touchdown_velocity is None:  # the first contact is the touchdown
                self.touchdown_velocity = (self.v[0], self.v[1], self.v[2])
            self.p[2] = -self.gear
            self.v = [0.0, 0.0, 0.0]
            a = (0.0, 0.0, 0.0)
        if self.on_ground and self.armed and self.landed_at is not None and now - self.landed_at > 0.3:
            self.armed, self.disarmed_at = False, now  # auto-disarm after touchdown
        self.specific_force = mat_t_vec(r, (a[0], a[1], a[2] - GRAVITY))

    # ------------------------------------------------------------ send
    def _due(self, name: str, period: float, now: float) -> bool:
        nxt = self._next.get(name)
        if nxt is None or now >= nxt:
            self._next[name] = (nxt if nxt is not None and now - nxt < period else now) + period
            return True
        return False

    def _send(self, now: float) -> None:
        mav = self.conn.mav
        boot = self.boot_s(now)
        boot_ms = int(boot * 1e3)
        if self.heartbeats_on and self._due("hb", 0.5, now):
            base = ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (ML.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            mav.heartbeat_send(ML.MAV_TYPE_QUADROTOR, ML.MAV_AUTOPILOT_PX4, base, self.mode << 16,
                               ML.MAV_STATE_ACTIVE)
            self.last_heartbeat_sent = now
        x, y, z, w = self.q
        iv = self.intervals
        if ML.MAVLINK_MSG_ID_HIGHRES_IMU in iv and self._due("imu", iv[ML.MAVLINK_MSG_ID_HIGHRES_IMU], now):
            a, g = self.specific_force, self.omega
            mav.highres_imu_send(int(boot * 1e6), a[0], a[1], a[2], g[0], g[1], g[2], 0.2, 0.0, 0.4, 1013.0,
                                 0.0, 0.0, 25.0, 0x3F, 0)
        if ML.MAVLINK_MSG_ID_ATTITUDE_QUATERNION in iv and self._due("att", iv[ML.MAVLINK_MSG_ID_ATTITUDE_QUATERNION],
                                                                      now):
            g = self.omega
            mav.attitude_quaternion_send(boot_ms, w, x, y, z, g[0], g[1], g[2], [0.0, 0.0, 0.0, 0.0])
        h = -self.p[2]
        r = frames.quaternion_to_rotation(self.q)
        d = h / r[2][2]
        if ML.MAVLINK_MSG_ID_DISTANCE_SENSOR in iv and self._due("dist", iv[ML.MAVLINK_MSG_ID_DISTANCE_SENSOR], now):
            mav.distance_sensor_send(boot_ms, 2, 1000, round(d * 100), ML.MAV_DISTANCE_SENSOR_LASER, 0,
                                     ML.MAV_SENSOR_ROTATION_PITCH_270, 255)
        if ML.MAVLINK_MSG_ID_OPTICAL_FLOW_RAD in iv and self._due("flow", iv[ML.MAVLINK_MSG_ID_OPTICAL_FLOW_RAD], now):
            flow_us = int((boot + FLOW_CLOCK_LEAD_S) * 1e6)
            if self._flow_start_us:
                acc = self._flow_acc
                mav.srcComponent = FLOW_COMPONENT
                mav.optical_flow_rad_send(flow_us, 0, flow_us - self._flow_start_us, acc[0], acc[1], acc[2], acc[3],
                                          acc[4], 2500, 255, 0, d)
                mav.srcComponent = 1
                self.flow_truth.append(FlowTruth(flow_us, self.unix_ns(boot),
                                                 (self.v[0] / h, self.v[1] / h, self.v[2] / h),
                                                 flow_us - self._flow_start_us))
            self._flow_start_us = flow_us
            self._flow_acc = [0.0] * 5
        if ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE in iv and self._due("ext", iv[ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE],
                                                                     now):
            mav.extended_sys_state_send(ML.MAV_VTOL_STATE_UNDEFINED, ML.MAV_LANDED_STATE_ON_GROUND if self.on_ground
                                        else ML.MAV_LANDED_STATE_IN_AIR)


__all__ = ["OFFBOARD", "POSCTL", "FlowTruth", "Kinematic", "ScriptedAutopilot", "Setpoint", "euler_quat"]
