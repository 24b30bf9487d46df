"""ROS 2 nodes on zenoh-ros2-sdk (an independent rmw_zenoh implementation, PyPI) for the rig's tests (issue 17).

The transport, keys, liveliness tokens, attachments and CDR are the SDK's; what a node computes comes
from the rig's pure libraries, as a ROS 2 driver's content: a camera driver (the camera renderer's
Renderer and pose extrapolation), a flow sensor (the flow estimator's OracleFlow) and a flight
controller (the controller's Controller). Messages arrive and leave as the SDK's (rosbags') classes.

The SDK keeps one module-level Zenoh session and one message registry: `ros2_peer` opens them on the
rig's router port (explicit tcp/127.0.0.1 endpoint, multicast scouting off: the SDK's default config)
with the message definitions read from a local tree, the protocol/msg files laid out as
<pkg>/msg/<Type>.msg (the SDK would otherwise clone ROS 2's interface repositories).
"""

from __future__ import annotations

import math
import queue
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber, get_message_class, message_registry
from zenoh_ros2_sdk.attachment import Attachment
from zenoh_ros2_sdk.session import ZenohSession

from protocol.definitions import MSG_DIR
from protocol.topics import (
    CAMERA_IMAGE,
    CAMERA_INFO,
    CONTROL_THRUST,
    DECK_INFO,
    DECK_ODOM,
    FLOW,
    VEHICLE_CONTACT,
    VEHICLE_IMU,
    VEHICLE_ODOM,
    topic,
)

WAIT = 10.0  # s, bound on every wait for the other side


def message_tree(root: Path) -> Path:
    """protocol/msg as the SDK reads it: <root>/<pkg>/msg/<Type>.msg."""
    for file in MSG_DIR.glob("*/*.msg"):
        (root / file.parent.name / "msg").mkdir(parents=True, exist_ok=True)
        shutil.copy(file, root / file.parent.name / "msg" / file.name)
    return root


@contextmanager
def ros2_peer(tree: Path, port: int) -> Iterator[ZenohSession]:
    """The SDK's session on the router at tcp/127.0.0.1:`port` and its registry on `tree`, reset after."""
    assert ZenohSession._instance is None, "an SDK session is already open"
    message_registry._registry = None
    # Opened first and explicitly: the registry would otherwise open one on the SDK's default port.
    session = ZenohSession.get_instance("127.0.0.1", port)
    message_registry.get_registry(str(tree))
    try:
        yield session
    finally:
        session.close()
        message_registry._registry = None


def ros2_name(key: str) -> str:
    """A rig key's ROS 2 topic name ("rig/flow" -> "/rig/flow"), spelled here, not by protocol.ros2_names."""
    return "/" + key


def type_of(key: str) -> str:
    return topic(key).type


def ros_msg(type_name: str, **fields: Any) -> Any:
    cls = get_message_class(type_name)
    assert cls is not None, type_name
    return cls(**fields)


def stamp_of(ns: int) -> Any:
    return ros_msg("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(ns: int, frame_id: str) -> Any:
    return ros_msg("std_msgs/msg/Header", stamp=stamp_of(ns), frame_id=frame_id)


def vector3(v: tuple[float, float, float]) -> Any:
    return ros_msg("geometry_msgs/msg/Vector3", x=float(v[0]), y=float(v[1]), z=float(v[2]))


def ns_of(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@dataclass(frozen=True, slots=True)
class Received:
    attachment: Attachment
    msg: Any
    arrival_ns: int  # time.time_ns() when the SDK handed the sample over


class Recording(ROS2Subscriber):
    """The SDK's subscriber, keeping each sample's rmw_zenoh attachment (decoded by the SDK) and arrival
    time beside the message it decodes."""

    def __init__(self, topic_name: str, msg_type: str, port: int, node_name: str | None = None) -> None:
        self.received: queue.Queue[Received] = queue.Queue()
        self._attachment: Attachment | None = None
        super().__init__(topic_name, msg_type, self._on_message, node_name=node_name, router_port=port)

    def _listener(self, sample: Any) -> None:  # the SDK's hook for every data sample (one thread per sub)
        raw = sample.attachment
        self._attachment = Attachment.from_bytes(raw.to_bytes()) if raw is not None else None
        super()._listener(sample)

    def _on_message(self, msg: Any) -> None:
        assert self._attachment is not None, "sample without attachment"
        self.received.put(Received(self._attachment, msg, time.time_ns()))

    def first(self, pred: Callable[[Any], bool], timeout: float = WAIT) -> Received:
        """The first sample from now on whose message satisfies `pred`."""
        deadline = time.monotonic() + timeout
        while True:
            r = self.received.get(timeout=max(0.0, deadline - time.monotonic()))
            if pred(r.msg):
                return r

    def take(self, n: int, timeout: float = WAIT) -> list[Received]:
        deadline = time.monotonic() + timeout
        return [self.received.get(timeout=max(0.0, deadline - time.monotonic())) for _ in range(n)]


class Latest:
    """The newest message of each subscribed topic (the SDK calls back on Zenoh's threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._msgs: dict[str, Any] = {}
        self._prev: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.arrived = threading.Condition(self._lock)

    def put(self, key: str, msg: Any) -> None:
        with self._lock:
            if key in self._msgs:
                self._prev[key] = self._msgs[key]
            self._msgs[key] = msg
            self.counts[key] = self.counts.get(key, 0) + 1
            self.arrived.notify_all()

    def get(self, key: str) -> Any:
        with self._lock:
            return self._msgs.get(key)

    def pair(self, key: str) -> tuple[Any, Any]:
        """(previous, newest) of `key`."""
        with self._lock:
            return self._prev.get(key), self._msgs.get(key)

    def wait(self, keys: list[str], timeout: float = WAIT) -> bool:
        with self._lock:
            return self.arrived.wait_for(lambda: all(k in self._msgs for k in keys), timeout)


class Periodic:
    """A node's timer on its own thread: `tick()` every 1/rate s of the monotonic clock; a tick that is due
    while the previous one ran late is dropped (no catch-up burst), as a camera drops frames."""

    def __init__(self, rate_hz: float, tick: Callable[[], None]) -> None:
        self.period = 1.0 / rate_hz
        self.tick = tick
        self.ticks = 0
        self.late = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=WAIT)
        assert not self._thread.is_alive(), "timer thread did not stop"
        if self.error is not None:
            raise self.error

    def _run(self) -> None:
        due = time.monotonic()
        while not self._stop.is_set():
            try:
                self.tick()
            except BaseException as exc:  # handed to stop(): a test must see the node's failure
                self.error = exc
                return
            self.ticks += 1
            due += self.period
            now = time.monotonic()
            if now > due:
                self.late += int((now - due) / self.period) + 1
                due += (int((now - due) / self.period) + 1) * self.period
            self._stop.wait(due - now)


class Node:
    """A ROS 2 node: SDK subscriptions into `latest`, SDK publishers, one timer."""

    def __init__(self, name: str, port: int) -> None:
        self.name = name
        self.port = port
        self.latest = Latest()
        self._subs: list[ROS2Subscriber] = []
        self.pubs: dict[str, ROS2Publisher] = {}
        self.sent: dict[str, int] = {}
        self.timer: Periodic | None = None

    def subscribe(self, key: str, callback: Callable[[Any], None] | None = None) -> None:
        def on_msg(msg: Any) -> None:
            self.latest.put(key, msg)
            if callback is not None:
                callback(msg)

        self._subs.append(ROS2Subscriber(ros2_name(key), type_of(key), on_msg, node_name=self.name,
                                         router_port=self.port))

    def advertise(self, key: str) -> None:
        self.pubs[key] = ROS2Publisher(ros2_name(key), type_of(key), node_name=self.name, router_port=self.port)
        self.sent[key] = 0

    def publish(self, key: str, **fields: Any) -> None:
        self.pubs[key].publish(**fields)
        self.sent[key] += 1

    def wait_matched(self, keys: list[str], timeout: float = WAIT) -> None:
        """Until each publisher has a matching subscriber (a put before that may be lost)."""
        deadline = time.monotonic() + timeout
        for key in keys:
            pub = self.pubs[key].pub
            while not pub.matching_status.matching:
                assert time.monotonic() < deadline, f"{self.name}: no subscriber matched {key} in {timeout} s"
                time.sleep(0.01)  # polling a status flag: the SDK exposes no blocking wait

    def run(self, rate_hz: float, tick: Callable[[], None]) -> None:
        self.timer = Periodic(rate_hz, tick)
        self.timer.start()

    def close(self) -> None:
        try:
            if self.timer is not None:
                self.timer.stop()
        finally:
            for sub in self._subs:
                sub.close()
            for pub in self.pubs.values():
                pub.close()


# ---------------------------------------------------------------- the drivers


class CameraDriver(Node):
    """A downward camera's ROS 2 driver: sensor_msgs/Image (mono8) and sensor_msgs/CameraInfo at the camera
    rate, stamped at exposure on the wall clock; the image rendered from the vehicle's and the deck's
    odometry at the exposure time, as the camera renderer does."""

    def __init__(self, cfg: dict[str, Any], port: int, name: str = "ros2_camera") -> None:
        from protocol.schema_fields import from_config
        from services.camera_renderer.config import CameraConfig

        super().__init__(name, port)
        self.camera = from_config(CameraConfig, cfg)
        self.renderer = self.camera.renderer()
        self.info = self.renderer.camera_info()
        self.epoch_ns = time.time_ns()
        self.skipped = 0
        self.stamps: list[int] = []  # exposure time (ns) of each frame sent
        self.subscribe(VEHICLE_ODOM)
        self.subscribe(DECK_ODOM)
        self.advertise(CAMERA_INFO)
        self.advertise(CAMERA_IMAGE)

    def start(self) -> None:
        self.wait_matched([CAMERA_INFO, CAMERA_IMAGE])
        self.run(self.camera.rate_hz, self.frame)

    def frame(self) -> None:
        from services.camera_renderer.node import extrapolate_pose, odom_acceleration

        prev, veh = self.latest.pair(VEHICLE_ODOM)
        deck = self.latest.get(DECK_ODOM)
        if veh is None or deck is None:
            self.skipped += 1
            return
        now = time.time_ns()
        accel = odom_acceleration(prev, veh) if prev is not None else (0.0, 0.0, 0.0)
        pos, q = extrapolate_pose(veh, (now - ns_of(veh.header.stamp)) / 1e9, accel)
        dp, dv = deck.pose.pose.position, deck.twist.twist.linear
        ddt = (now - ns_of(deck.header.stamp)) / 1e9
        deck_pos = (dp.x + dv.x * ddt, dp.y + dv.y * ddt, dp.z + dv.z * ddt)
        if deck_pos[2] - pos[2] <= 1e-3:
            self.skipped += 1  # at or below the deck surface: nothing to see
            return
        index = round((now - self.epoch_ns) / 1e9 * self.camera.rate_hz)
        img = self.renderer.render(pos, q, deck_pos, frame_index=index)
        info = self.info
        h = header(now, "camera_optical")
        roi = ros_msg("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0,
                      do_rectify=False)
        self.publish(CAMERA_INFO, header=h, height=info["height"], width=info["width"],
                     distortion_model=info["distortion_model"], d=np.asarray(info["d"], dtype=np.float64),
                     k=np.asarray(info["k"], dtype=np.float64), r=np.asarray(info["r"], dtype=np.float64),
                     p=np.asarray(info["p"], dtype=np.float64), binning_x=0, binning_y=0, roi=roi)
        self.publish(CAMERA_IMAGE, header=h, height=img.shape[0], width=img.shape[1], encoding="mono8",
                     is_bigendian=0, step=img.shape[1], data=np.ascontiguousarray(img).reshape(-1))
        self.stamps.append(now)


class FlowSensor(Node):
    """An optical-flow sensor's ROS 2 driver: rig_msgs/OpticalFlow on /rig/flow at flow.rate_hz, the oracle
    flow w = (v - v_deck) / h of the odometry (eqs 7, 23), stamped with the vehicle sample's time."""

    def __init__(self, cfg: dict[str, Any], port: int, name: str = "ros2_flow", bad_every: int = 0) -> None:
        """bad_every > 0: every bad_every-th flow carries a non-finite w_x (a sensor's glitch), which the
        rig must refuse, count and record like any other publisher's."""
        from services.flow_estimator.oracle import OracleFlow

        super().__init__(name, port)
        self.rate_hz = float(cfg["flow"]["rate_hz"])
        self.oracle = OracleFlow(float(cfg["flow"]["noise"]), int(cfg["run"]["seed"]))
        self.prev_ns: int | None = None
        self.w_sent: list[tuple[int, tuple[float, float, float]]] = []
        self.bad_every = bad_every
        self.bad_sent: list[int] = []  # stamps (ns) of the glitches
        self.subscribe(VEHICLE_ODOM)
        self.subscribe(DECK_ODOM)
        self.advertise(FLOW)

    def start(self) -> None:
        self.wait_matched([FLOW])
        self.run(self.rate_hz, self.tick)

    def tick(self) -> None:
        veh, deck = self.latest.get(VEHICLE_ODOM), self.latest.get(DECK_ODOM)
        if veh is None or deck is None:
            return
        t_ns = ns_of(veh.header.stamp)
        if self.prev_ns is not None and t_ns <= self.prev_ns:
            return  # no new odometry since the last flow
        dv = deck.twist.twist.linear
        deck_z = deck.pose.pose.position.z + dv.z * (t_ns - ns_of(deck.header.stamp)) / 1e9
        p, v = veh.pose.pose.position, veh.twist.twist.linear
        sample = self.oracle.measure((p.x, p.y, p.z), (v.x, v.y, v.z), deck_z, (dv.x, dv.y, dv.z))
        w = sample.w if sample is not None else (0.0, 0.0, 0.0)
        bad = self.bad_every > 0 and (len(self.w_sent) + len(self.bad_sent)) % self.bad_every == self.bad_every - 1
        if bad:
            w = (math.nan, w[1], w[2])
        ok, failed = 0, 2  # rig_msgs/OpticalFlow STATUS_OK, STATUS_FAILED
        self.publish(FLOW, header=header(t_ns, "world_ned"), stamp_prev=stamp_of(self.prev_ns or t_ns),
                     w=vector3(w), w_body=vector3((0.0, 0.0, 0.0)), n_points=0, n_tracked=0,
                     quality=1.0 if sample is not None else 0.0, residual=0.0,
                     status=ok if sample is not None else failed, source="oracle")
        if bad:
            self.bad_sent.append(t_ns)
        else:
            self.w_sent.append((t_ns, w))
        self.prev_ns = t_ns


class FlightController(Node):
    """A flight controller's ROS 2 node: the rig's Controller (hover eq 8, landing eq 25, phases) on
    /rig/flow, /rig/vehicle/imu, /rig/deck/info and /rig/vehicle/contact, publishing
    rig_msgs/ThrustCommand on /rig/control/thrust at controller.rate_hz. Its clock: seconds since its
    first step; it ignores its inputs until then. It commands the landing itself after `land_after` s
    of hover (scenario.land_at is not used: a starved peer may take seconds to step first)."""

    def __init__(self, cfg: dict[str, Any], port: int, land_after: float, name: str = "ros2_controller") -> None:
        from services.controller.controller import Controller
        from services.controller.node import controller_config

        super().__init__(name, port)
        self.rate_hz = float(cfg["controller"]["rate_hz"])
        self.ctl = Controller(replace(controller_config(cfg), land_at=None))
        self.land_after = land_after
        self.hover_since: float | None = None
        self.land_sent = False
        self.lock = threading.Lock()  # the Controller is called from the SDK's threads and the timer's
        self.epoch_ns = 0  # set by the first step
        self.phases: list[tuple[float, str]] = []  # (t, phase) at each change
        self.changed = threading.Condition()
        self.status: list[Any] = []  # services.controller.outputs.ControllerStatus of each step
        self.events: list[tuple[float, str]] = []  # (t, code) of the controller's events
        self.subscribe(FLOW, self.on_flow)
        self.subscribe(VEHICLE_IMU, self.on_imu)
        self.subscribe(DECK_INFO, self.on_deck_info)
        self.subscribe(VEHICLE_CONTACT, self.on_contact)
        self.advertise(CONTROL_THRUST)

    def t(self, ns: int | None = None) -> float:
        return ((time.time_ns() if ns is None else ns) - self.epoch_ns) / 1e9

    def on_flow(self, msg: Any) -> None:
        with self.lock:
            if not self.epoch_ns:
                return
            self.ctl.on_flow(self.t(), (msg.w.x, msg.w.y, msg.w.z), float(msg.quality), int(msg.status),
                             self.t(ns_of(msg.header.stamp)))

    def on_imu(self, msg: Any) -> None:
        a, q = msg.linear_acceleration, msg.orientation
        with self.lock:
            if not self.epoch_ns:
                return
            self.ctl.on_imu(self.t(), self.t(ns_of(msg.header.stamp)), (a.x, a.y, a.z), (q.x, q.y, q.z, q.w))

    def on_deck_info(self, msg: Any) -> None:
        with self.lock:
            if self.epoch_ns:
                self.ctl.set_deck_bound(float(msg.max_vertical_acceleration), self.t())

    def on_contact(self, msg: Any) -> None:
        if msg.in_contact:
            with self.lock:
                if self.epoch_ns:
                    self.ctl.on_contact(self.t())

    @property
    def phase(self) -> str:
        with self.lock:
            return str(self.ctl.phase)

    def wait_phase(self, phase: str, timeout: float) -> bool:
        with self.changed:
            return self.changed.wait_for(lambda: any(p == phase for _t, p in self.phases), timeout)

    def start(self) -> None:
        self.wait_matched([CONTROL_THRUST])
        self.run(self.rate_hz, self.step)

    def step(self) -> None:
        with self.lock:
            now = time.time_ns()
            if not self.epoch_ns:
                self.epoch_ns = now
            t = self.t(now)
            if str(self.ctl.phase) == "hover" and not self.land_sent:
                if self.hover_since is None:
                    self.hover_since = t
                elif t - self.hover_since >= self.land_after:
                    self.land_sent = self.ctl.command("land", {}, t)[0]  # (refused without healthy flow)
            out = self.ctl.step(t)
            events = [*out.events, *self.ctl.pop_events()]
        self.events.extend((e.time, e.code) for e in events)
        st = out.status
        if not self.phases or self.phases[-1][1] != st.phase:
            with self.changed:
                self.phases.append((out.t, st.phase))
                self.changed.notify_all()
        self.status.append(st)
        input_ns = self.epoch_ns + round(out.input_stamp * 1e9) if out.input_stamp is not None else 0
        q = out.attitude
        self.publish(CONTROL_THRUST, header=header(now, "world_ned"), input_stamp=stamp_of(input_ns),
                     u=vector3(out.u), thrust=float(out.thrust),
                     attitude=ros_msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
                     yaw=float(out.yaw))
