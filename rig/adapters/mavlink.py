"""`rig adapter mavlink --connect URL`: a flight controller and flow sensor in place of vehicle-plant
and flow-estimator.

From the autopilot (pymavlink, MAVLink 2, common dialect):
  HIGHRES_IMU (or SCALED_IMU) + ATTITUDE_QUATERNION / ATTITUDE -> rig/vehicle/imu (body FRD, orientation
      body -> NED; published once an attitude is known)
  OPTICAL_FLOW_RAD (+ DISTANCE_SENSOR facing down)             -> rig/flow (source "mavlink"; derotated,
      into world NED with the attitude, w_z from the range rate; see rig.adapters.mavlink_codec)
  EXTENDED_SYS_STATE landed_state                              -> rig/vehicle/contact (touchdown, lift-off)
To the autopilot:
  rig/control/thrust -> SET_ATTITUDE_TARGET (q, thrust / mavlink.max_thrust, body rates ignored), under the
      offboard rules of rig.adapters.mavlink_offboard
  HEARTBEAT at 1 Hz (onboard controller or GCS), SET_MESSAGE_INTERVAL for each stream until it arrives,
  MAV_CMD_COMPONENT_ARM_DISARM / MAV_CMD_DO_SET_MODE (offboard) only when mavlink.arm / request_offboard.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections import deque
from typing import Any

from protocol import frames
from protocol import messages as m
from protocol.interface import Input, Output, ServiceInterface, Timer
from protocol.stamps import to_ns, to_time
from protocol.topics import CONTROL_THRUST, FLOW, VEHICLE_CONTACT, VEHICLE_IMU
from rig.adapters import mavlink_codec as mc
from rig.adapters.base import AdapterContext, run_node
from rig.adapters.mavlink_offboard import Offboard, OffboardConfig
from rig.config import ConfigError
from rig.runtime import clock

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

mavutil.set_dialect("common")
ML = mavutil.mavlink

# message id -> (name, config key of the requested rate)
STREAMS = {ML.MAVLINK_MSG_ID_HIGHRES_IMU: ("HIGHRES_IMU", "imu_rate_hz"),
           ML.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: ("ATTITUDE_QUATERNION", "attitude_rate_hz"),
           ML.MAVLINK_MSG_ID_OPTICAL_FLOW_RAD: ("OPTICAL_FLOW_RAD", "flow_rate_hz"),
           ML.MAVLINK_MSG_ID_DISTANCE_SENSOR: ("DISTANCE_SENSOR", "distance_rate_hz"),
           ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: ("EXTENDED_SYS_STATE", None)}
STATE_RATE_HZ = 5.0
RECENT_S = 3.0  # (s) flow kept for the touchdown velocity: PX4's land detector reports 0.3-2 s late
NOT_AUTOPILOTS = (ML.MAV_TYPE_GCS, ML.MAV_TYPE_ONBOARD_CONTROLLER)
DOWNWARD = ML.MAV_SENSOR_ROTATION_PITCH_270


def connect(url: str, system_id: int, component_id: int) -> Any:
    if "," in url and ":" not in url.split(",", 1)[0]:  # /dev/ttyACM0,921600
        device, baud = url.rsplit(",", 1)
        return mavutil.mavlink_connection(device, baud=int(baud), source_system=system_id,
                                          source_component=component_id)
    return mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id)


def ids(cfg: dict[str, Any]) -> tuple[int, int, int]:
    """(system id, component id, MAV_TYPE) of the bridge."""
    c = cfg["mavlink"]
    gcs = c["role"] == "gcs"
    return (c["system_id"] or (255 if gcs else 1), c["component_id"] or (190 if gcs else 191),
            ML.MAV_TYPE_GCS if gcs else ML.MAV_TYPE_ONBOARD_CONTROLLER)


class Bridge:
    """Runs on the node's executor thread: every MAVLink message is handed over with call_soon."""

    def __init__(self, node: Any, conn: Any, cfg: dict[str, Any]) -> None:
        self.node, self.conn, self.cfg = node, conn, cfg
        c = cfg["mavlink"]
        self.c = c
        self.max_thrust = c["max_thrust"] or cfg["vehicle"]["thrust_max"]
        self.mount_yaw = math.radians(c["flow_yaw_deg"])
        self.sysid, self.compid, self.mav_type = ids(cfg)
        self.offboard = Offboard(OffboardConfig.from_config(c))
        self.range = mc.RangeRate(c["range_window"])
        self.clocks: dict[tuple[int, int], mc.ClockMap] = {}
        self.target: tuple[int, int] | None = None
        self.attitude: mc.Quat | None = None
        self.yaw_hold: float | None = None
        self.highres = False
        self.landed: int | None = None
        self.was_in_air = False
        self.recent_v: deque[tuple[float, mc.Vec3, float]] = deque()  # (t, w h, h) of the last RECENT_S
        self.seen: dict[str, int] = {}
        self.requested: dict[int, int] = {}
        self.last_request: dict[int, float] = {}
        self.published = {"imu": 0, "flow": 0, "contact": 0}
        self.t0 = time.monotonic()
        self.imu_pub = node.publisher(VEHICLE_IMU)
        self.flow_pub = node.publisher(FLOW)
        self.contact_pub = node.publisher(VEHICLE_CONTACT)

    # ------------------------------------------------------------ helpers
    def now(self) -> float:
        return self.node.now_ns() / 1e9

    def stamp_ns(self, msg: Any, remote_ns: int, arrival_ns: int) -> int:
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        clock = self.clocks.get(key)
        if clock is None:
            clock = self.clocks[key] = mc.ClockMap()
        return clock.to_unix(remote_ns, arrival_ns)

    def boot_ms(self) -> int:
        return int((time.monotonic() - self.t0) * 1e3) & 0xFFFFFFFF

    def flush_events(self) -> None:
        for code, text, level in self.offboard.pop_events():
            if code == "mavlink.priming":
                self.yaw_hold = None  # latched again at the first set-point of this engagement
            self.node.event(code, text, level=level, state=self.offboard.state)

    # ------------------------------------------------------------ MAVLink in
    def handle(self, msg: Any, arrival_ns: int) -> None:
        kind = msg.get_type()
        self.seen[kind] = self.seen.get(kind, 0) + 1
        handler = getattr(self, "on_" + kind.lower(), None)
        if handler is not None:
            handler(msg, arrival_ns)
        self.flush_events()

    def on_heartbeat(self, msg: Any, arrival_ns: int) -> None:
        if msg.type in NOT_AUTOPILOTS or msg.autopilot == ML.MAV_AUTOPILOT_INVALID:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.target is None:
            self.target = src
            self.node.event("mavlink.autopilot", f"autopilot {src[0]}/{src[1]} (type {msg.type}, autopilot "
                            f"{msg.autopilot})", system=src[0], component=src[1])
        if src != self.target:
            return
        self.offboard.heartbeat(self.now(), mc.is_armed(msg.base_mode), mc.is_offboard(msg.base_mode, msg.custom_mode),
                                mavutil.mode_string_v10(msg))

    def on_command_ack(self, msg: Any, arrival_ns: int) -> None:
        ok = msg.result == ML.MAV_RESULT_ACCEPTED
        self.node.event("mavlink.command_ack", f"command {msg.command}: result {msg.result}",
                        level=20 if ok else 30, command=msg.command, result=msg.result)

    def on_attitude_quaternion(self, msg: Any, arrival_ns: int) -> None:
        self.attitude = mc.normalized(mc.wxyz_to_xyzw((msg.q1, msg.q2, msg.q3, msg.q4)))

    def on_attitude(self, msg: Any, arrival_ns: int) -> None:
        if "ATTITUDE_QUATERNION" not in self.seen:
            self.attitude = mc.euler_to_quaternion(msg.roll, msg.pitch, msg.yaw)

    def on_highres_imu(self, msg: Any, arrival_ns: int) -> None:
        self.highres = True
        self.publish_imu(self.stamp_ns(msg, msg.time_usec * 1000, arrival_ns), (msg.xgyro, msg.ygyro, msg.zgyro),
                         (msg.xacc, msg.yacc, msg.zacc))

    def on_scaled_imu(self, msg: Any, arrival_ns: int) -> None:
        if self.highres:
            return
        gyro, acc = mc.scaled_imu(msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
        self.publish_imu(self.stamp_ns(msg, msg.time_boot_ms * 10**6, arrival_ns), gyro, acc)

    def publish_imu(self, stamp_ns: int, gyro: tuple[float, ...], acc: tuple[float, ...]) -> None:
        q = self.attitude
        if q is None:
            return  # the flow estimator and the ground station need the orientation
        self.imu_pub.publish(m.Imu(
            header=m.Header(stamp=to_time(stamp_ns), frame_id=frames.BODY),
            orientation=m.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
            angular_velocity=m.Vector3(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2])),
            linear_acceleration=m.Vector3(x=float(acc[0]), y=float(acc[1]), z=float(acc[2]))))
        self.published["imu"] += 1

    def tilt_cos(self) -> float | None:
        if self.attitude is None:
            return None
        return frames.quaternion_to_rotation(self.attitude)[2][2]

    def on_distance_sensor(self, msg: Any, arrival_ns: int) -> None:
        c = self.tilt_cos()
        if msg.orientation != DOWNWARD or c is None or not msg.min_distance <= msg.current_distance <= msg.max_distance:
            return
        t = self.stamp_ns(msg, msg.time_boot_ms * 10**6, arrival_ns) / 1e9
        self.range.add(t, msg.current_distance / 100.0 * c)

    def on_optical_flow_rad(self, msg: Any, arrival_ns: int) -> None:
        stamp = self.stamp_ns(msg, msg.time_usec * 1000, arrival_ns)
        c = self.tilt_cos()
        if c is None:
            return
        if msg.distance >= 0:
            self.range.add((stamp - msg.time_delta_distance_us * 1000) / 1e9, msg.distance * c)
        f = mc.FlowRad(msg.integration_time_us, msg.integrated_x, msg.integrated_y, msg.integrated_xgyro,
                       msg.integrated_ygyro, msg.quality, msg.distance)
        vd = mc.derotated_velocity_over_distance(f, self.mount_yaw)
        hr = self.range.estimate(stamp / 1e9)
        w_z = -hr[1] / hr[0] if hr is not None and hr[0] > 1e-3 else None
        res = mc.world_flow(vd, self.attitude, w_z) if vd is not None and self.attitude is not None else None
        status = m.OpticalFlow.STATUS_OK
        if res is None or msg.quality < self.c["min_flow_quality"]:
            status, res = m.OpticalFlow.STATUS_FAILED, ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        elif w_z is None:
            status = m.OpticalFlow.STATUS_DEGRADED  # vertical flow unknown (no range): w_z = 0
        w, wb = res
        if status == m.OpticalFlow.STATUS_OK and hr is not None:
            t = stamp / 1e9
            self.recent_v.append((t, (w[0] * hr[0], w[1] * hr[0], w[2] * hr[0]), hr[0]))
            while self.recent_v[0][0] < t - RECENT_S:
                self.recent_v.popleft()
        quality = msg.quality / 255.0 if status != m.OpticalFlow.STATUS_FAILED else 0.0
        self.flow_pub.publish(m.OpticalFlow(
            header=m.Header(stamp=to_time(stamp), frame_id=frames.WORLD),
            stamp_prev=to_time(stamp - msg.integration_time_us * 1000),
            w=m.Vector3(x=w[0], y=w[1], z=w[2]), w_body=m.Vector3(x=wb[0], y=wb[1], z=wb[2]),
            n_points=0, n_tracked=0, quality=quality, residual=0.0, status=status, source="mavlink"))
        self.published["flow"] += 1

    def on_extended_sys_state(self, msg: Any, arrival_ns: int) -> None:
        state, before = msg.landed_state, self.landed
        self.landed = state
        if state in (ML.MAV_LANDED_STATE_IN_AIR, ML.MAV_LANDED_STATE_LANDING, ML.MAV_LANDED_STATE_TAKEOFF):
            if before == ML.MAV_LANDED_STATE_ON_GROUND and self.was_in_air:
                self.publish_contact(False)
            self.was_in_air = True
        elif state == ML.MAV_LANDED_STATE_ON_GROUND and before != state and self.was_in_air:
            self.publish_contact(True)

    def publish_contact(self, touching: bool) -> None:
        """Contact from the autopilot's land detector (it reports late, after the range has settled): the
        relative velocity is the fastest descent (w h) of the flow in the 0.5 s before the height
        settled (mavlink_codec.touchdown_velocity)."""
        h = self.range.samples[-1][1] if self.range.samples else 0.0
        v = mc.touchdown_velocity(self.recent_v, self.now())
        self.contact_pub.publish(m.Contact(header=m.Header(stamp=self.node.stamp(), frame_id=frames.WORLD),
                                           in_contact=touching, height=h,
                                           relative_velocity=m.Vector3(x=v[0], y=v[1], z=v[2])))
        self.published["contact"] += 1
        self.node.event("touchdown" if touching else "liftoff", "autopilot landed state: "
                        f"{'on ground' if touching else 'in air'}", height=round(h, 3))

    # ------------------------------------------------------------ MAVLink out
    def on_thrust(self, msg: Any) -> None:
        now = self.now()
        if self.target is None or self.attitude is None:
            return
        if not self.offboard.may_send(now, to_ns(msg.header.stamp) / 1e9):
            return
        if self.c["yaw"] == "hold" and self.yaw_hold is None:
            self.yaw_hold = mc.yaw_of(self.attitude)
        u = (msg.u.x, msg.u.y, msg.u.z)
        q = (msg.attitude.x, msg.attitude.y, msg.attitude.z, msg.attitude.w)
        q_wxyz, thrust = mc.attitude_target(u, msg.thrust, q, self.max_thrust,
                                            self.yaw_hold if self.c["yaw"] == "hold" else None)
        self.conn.mav.set_attitude_target_send(self.boot_ms(), self.target[0], self.target[1],
                                               mc.TYPE_MASK_ATTITUDE_THRUST, list(q_wxyz), 0.0, 0.0, 0.0, thrust)
        self.offboard.mark_sent(now)

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(self.mav_type, ML.MAV_AUTOPILOT_INVALID, 0, 0, ML.MAV_STATE_ACTIVE)

    def tick(self) -> None:
        now = self.now()
        for request in self.offboard.tick(now):
            self.command(request)
        self.request_streams(now)
        self.flush_events()

    def command(self, request: str) -> None:
        assert self.target is not None
        if request == "arm":
            self.conn.mav.command_long_send(self.target[0], self.target[1], ML.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                            1, 0, 0, 0, 0, 0, 0)
        elif request == "offboard":
            self.conn.mav.command_long_send(self.target[0], self.target[1], ML.MAV_CMD_DO_SET_MODE, 0,
                                            ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mc.PX4_MAIN_MODE_OFFBOARD, 0,
                                            0, 0, 0, 0)
        self.node.event("mavlink.request", f"requested {request}", request=request)

    def request_streams(self, now: float) -> None:
        """SET_MESSAGE_INTERVAL for each wanted stream, once a second until it arrives (10 tries)."""
        if self.target is None:
            return
        for msg_id, (name, key) in STREAMS.items():
            rate = STATE_RATE_HZ if key is None else float(self.c[key])
            if rate <= 0 or name in self.seen or self.requested.get(msg_id, 0) >= 10:
                continue
            if now - self.last_request.get(msg_id, -1e9) < 1.0:
                continue
            self.conn.mav.command_long_send(self.target[0], self.target[1], ML.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            msg_id, 1e6 / rate, 0, 0, 0, 0, 0)
            self.requested[msg_id] = self.requested.get(msg_id, 0) + 1
            self.last_request[msg_id] = now

    # ------------------------------------------------------------ operator
    def on_command(self, name: str, args: dict[str, str]) -> tuple[bool, str] | None:
        if name != "set" or "engage" not in args:
            return None
        result = self.offboard.engage(self.now())
        self.flush_events()
        return result

    def params(self) -> dict[str, Any]:
        ob = self.offboard
        return {"state": ob.state, "reason": ob.reason, "mode": ob.mode, "armed": ob.armed,
                "setpoints_sent": ob.sent, "autopilot": list(self.target) if self.target else None,
                "received": dict(self.seen), "published": dict(self.published),
                "stream_requests": {STREAMS[k][0]: n for k, n in self.requested.items()},
                "max_thrust": self.max_thrust, "yaw_hold": self.yaw_hold}


# What the adapter speaks: a flight controller in place of vehicle-plant (its IMU, its land detector)
# and, with an optical-flow sensor, of flow-estimator.
INTERFACE = ServiceInterface(
    name="mavlink-adapter", node="rig.adapters.mavlink",
    summary="A MAVLink flight controller (PX4, ArduPilot) in place of vehicle-plant and flow-estimator.",
    inputs=(Input(CONTROL_THRUST, note="sent as SET_ATTITUDE_TARGET"),),
    outputs=(Output(VEHICLE_IMU), Output(FLOW), Output(VEHICLE_CONTACT)),
    timers=(Timer("heartbeat", 1.0), Timer("offboard", 20.0, "set-point stream and offboard state machine")))


def main(args: argparse.Namespace, cfg: dict[str, Any]) -> int:
    url = args.connect or cfg["mavlink"]["connect"]
    if not url:
        raise ConfigError("rig adapter mavlink: no connection (--connect URL or mavlink.connect)")
    sysid, compid, _ = ids(cfg)

    def setup(node: Any, ctx: AdapterContext) -> None:
        conn = connect(url, sysid, compid)
        bridge = Bridge(node, conn, cfg)

        def read() -> None:
            while not ctx.stop.is_set():
                msg = conn.recv_match(blocking=True, timeout=0.2)
                if msg is None or msg.get_type() == "BAD_DATA":
                    continue
                arrival = clock.now_ns()
                node.call_soon(lambda msg=msg, arrival=arrival: bridge.handle(msg, arrival))

        node.subscribe(CONTROL_THRUST, bridge.on_thrust)
        node.timer("heartbeat", bridge.heartbeat)
        node.timer("offboard", bridge.tick)
        node.on_command(bridge.on_command)
        node.on_params(bridge.params)
        node.on_shutdown(conn.close)
        ctx.thread(read, "mavlink-reader")

    return run_node(args.name, cfg, setup, INTERFACE)
