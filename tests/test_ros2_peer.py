"""An independent rmw_zenoh implementation as the ROS 2 peer of the rig's encodings (issue 17).

The peer is zenoh-ros2-sdk (PyPI), a pure-Python ROS 2 client over eclipse-zenoh: its own key and
token builders, its own REP 2016 hash computation, its own attachment codec and rosbags' CDR decoder.
The rig's side is plain Zenoh with protocol.ros2_names' keys, tokens and attachments and
protocol.codec's payloads, on a router listening on its own loopback port (multicast scouting off),
as the rig's router stands in for rmw_zenohd. These tests check protocol.ros2_names' encodings alone,
without a rig; tests/test_ros2_drivers.py puts the same peer beside a real real-time rig.

The peer reads message definitions from a local tree (it would otherwise clone ROS 2's interface
repositories): the protocol/msg files laid out as <pkg>/msg/<Type>.msg.
"""

from __future__ import annotations

import hashlib
import json
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from zenoh_ros2_sdk import ROS2Publisher, discovery, get_message_class, message_registry
from zenoh_ros2_sdk.session import ZenohSession

from protocol import codec
from protocol import ros2_names as rn
from protocol.messages import (
    Header,
    Image,
    Imu,
    Odometry,
    Point,
    Pose,
    PoseWithCovariance,
    Quaternion,
    Time,
    Twist,
    TwistWithCovariance,
    Vector3,
)
from protocol.topics import CAMERA_IMAGE, CAMERA_INFO, FLOW, VEHICLE_IMU, VEHICLE_ODOM
from tests.conftest import free_port
from tests.ros2_peer_drivers import WAIT, Received, Recording, message_tree


class RigSide:
    """The rig's end: one router session, ROS 2 nodes as tokens, publishers with rmw_zenoh attachments."""

    def __init__(self) -> None:
        self.port = free_port()
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("router"))
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{self.port}"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.zid = str(self.session.info.zid())
        self.tokens: list[Any] = []
        self.publishers: dict[str, tuple[Any, bytes, list[int]]] = {}  # key -> publisher, gid, [seq]
        self._next_id = 0

    def _id(self) -> int:
        self._next_id += 1
        return self._next_id

    def node(self, service: str) -> rn.NodeId:
        node = rn.NodeId(0, self.zid, self._id(), rn.node_name(service))
        self.tokens.append(self.session.liveliness().declare_token(rn.node_token(node)))
        return node

    def advertise(self, node: rn.NodeId, key: str, type_name: str, qos: rn.Qos = rn.SENSOR_DATA_QOS) -> None:
        token = rn.endpoint_token(node, self._id(), "MP", rn.topic_name(key), type_name, qos)
        self.tokens.append(self.session.liveliness().declare_token(token))
        gid = hashlib.sha256(token.encode()).digest()[:rn.GID_SIZE]
        pub = self.session.declare_publisher(rn.data_key(0, rn.topic_name(key), type_name))
        self.publishers[key] = (pub, gid, [0])

    def subscribe_token(self, node: rn.NodeId, key: str, type_name: str) -> None:
        token = rn.endpoint_token(node, self._id(), "MS", rn.topic_name(key), type_name, rn.SENSOR_DATA_QOS)
        self.tokens.append(self.session.liveliness().declare_token(token))

    def wait_matched(self, key: str) -> None:
        pub = self.publishers[key][0]
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda status: matched.set() if status.matching else None)
        try:
            assert pub.matching_status.matching or matched.wait(WAIT), f"no subscriber matched {key}"
        finally:
            listener.undeclare()

    def publish(self, key: str, msg: Any) -> int:
        pub, gid, seq = self.publishers[key]
        seq[0] += 1
        pub.put(codec.encode(msg), encoding=zenoh.Encoding("application/cdr"),
                attachment=rn.pack_attachment(seq[0], time.time_ns(), gid))
        return seq[0]

    def gid(self, key: str) -> bytes:
        return self.publishers[key][1]

    def close(self) -> None:
        for token in self.tokens:
            token.undeclare()
        for pub, _gid, _seq in self.publishers.values():
            pub.undeclare()
        self.session.close()


@pytest.fixture
def rig() -> Iterator[RigSide]:
    side = RigSide()
    yield side
    side.close()


@pytest.fixture
def peer(tmp_path: Path) -> Iterator[Path]:
    """The SDK's module-level registry and session, reset around each test."""
    tree = message_tree(tmp_path / "msgs")
    assert ZenohSession._instance is None
    message_registry._registry = None
    message_registry.get_registry(str(tree))
    yield tree
    if ZenohSession._instance is not None:
        ZenohSession._instance.close()
    message_registry._registry = None


def stamp(sec: int) -> Header:
    return Header(Time(sec, 250_000_000), "world_ned")


def odometry(i: int) -> Odometry:
    cov = tuple(float(i * 100 + k) for k in range(36))
    return Odometry(
        header=stamp(i), child_frame_id="body_frd",
        pose=PoseWithCovariance(Pose(Point(1.0 + i, -2.0, -10.5), Quaternion(0.0, 0.0, 0.6, 0.8)), cov),
        twist=TwistWithCovariance(Twist(Vector3(0.5, 0.25 * i, -1.0), Vector3(0.0, 0.01, -0.02)), cov[::-1]),
    )


def imu(i: int) -> Imu:
    return Imu(header=Header(Time(i, 0), "body_frd"), orientation=Quaternion(0.0, 0.0, 0.0, 1.0),
               orientation_covariance=(0.1,) * 9, angular_velocity=Vector3(0.001 * i, -0.002, 0.003),
               angular_velocity_covariance=(0.2,) * 9, linear_acceleration=Vector3(0.0, 0.1, -9.81),
               linear_acceleration_covariance=(0.3,) * 9)


def image(i: int) -> Image:
    pixels = bytes((x * 7 + i) % 256 for x in range(24 * 16))
    return Image(header=Header(Time(i, 5), "camera_optical"), height=16, width=24, encoding="mono8",
                 is_bigendian=0, step=24, data=pixels)


def check_attachments(items: list[Received], gid: bytes, since_ns: int) -> None:
    """rmw_zenoh's: sequence numbers 1, 2, ... by one; source timestamps on the wall clock, in order."""
    attachments = [r.attachment for r in items]
    assert [a.sequence_id for a in attachments] == list(range(1, len(items) + 1))
    assert all(a.gid == gid and len(a.gid) == rn.GID_SIZE for a in attachments)
    stamps = [a.timestamp_ns for a in attachments]
    assert stamps == sorted(stamps)
    assert since_ns <= stamps[0] and stamps[-1] <= time.time_ns()


def test_peer_lists_the_rig_topics_with_their_types(rig: RigSide, peer: Path) -> None:
    plant = rig.node("vehicle-plant")
    rig.advertise(plant, VEHICLE_ODOM, "nav_msgs/msg/Odometry")
    rig.advertise(plant, VEHICLE_IMU, "sensor_msgs/msg/Imu")
    camera = rig.node("camera-renderer")
    rig.advertise(camera, CAMERA_IMAGE, "sensor_msgs/msg/Image")
    rig.advertise(camera, CAMERA_INFO, "sensor_msgs/msg/CameraInfo")
    flow = rig.node("flow-estimator")
    rig.subscribe_token(flow, CAMERA_IMAGE, "sensor_msgs/msg/Image")
    rig.advertise(flow, FLOW, "rig_msgs/msg/OpticalFlow")

    listed = dict(discovery.get_topic_names_and_types(router_port=rig.port, timeout=WAIT))

    assert listed == {
        "/rig/vehicle/odom": ["nav_msgs/msg/Odometry"],
        "/rig/vehicle/imu": ["sensor_msgs/msg/Imu"],
        "/rig/camera/image": ["sensor_msgs/msg/Image"],
        "/rig/camera/info": ["sensor_msgs/msg/CameraInfo"],
        "/rig/flow": ["rig_msgs/msg/OpticalFlow"],
    }
    info = discovery.get_topic_info("/rig/camera/image", router_port=rig.port, timeout=WAIT, verbose=True)
    assert info is not None
    assert (info.publisher_count, info.subscriber_count) == (1, 1)
    assert [p.node_name for p in info.publishers] == ["camera_renderer"]
    assert [s.node_name for s in info.subscribers] == ["flow_estimator"]
    assert info.publishers[0].type_hash == rn.type_hash("sensor_msgs/msg/Image")
    assert rn.parse_qos(info.publishers[0].qos) == rn.SENSOR_DATA_QOS


def test_peer_receives_odometry_imu_and_images_with_valid_attachments(rig: RigSide, peer: Path) -> None:
    plant = rig.node("vehicle-plant")
    rig.advertise(plant, VEHICLE_ODOM, "nav_msgs/msg/Odometry")
    rig.advertise(plant, VEHICLE_IMU, "sensor_msgs/msg/Imu")
    camera = rig.node("camera-renderer")
    rig.advertise(camera, CAMERA_IMAGE, "sensor_msgs/msg/Image")
    subs = {
        VEHICLE_ODOM: Recording("/rig/vehicle/odom", "nav_msgs/msg/Odometry", rig.port),
        VEHICLE_IMU: Recording("/rig/vehicle/imu", "sensor_msgs/msg/Imu", rig.port),
        CAMERA_IMAGE: Recording("/rig/camera/image", "sensor_msgs/msg/Image", rig.port),
    }
    # The peer derived the same data keys on its own (its type hashes from the .msg texts).
    for key, sub in subs.items():
        assert sub.keyexpr == rn.data_key(0, rn.topic_name(key), sub.msg_type)
        rig.wait_matched(key)

    since = time.time_ns()
    sent = {VEHICLE_ODOM: [odometry(i) for i in range(3)], VEHICLE_IMU: [imu(i) for i in range(4)],
            CAMERA_IMAGE: [image(i) for i in range(2)]}
    for key, msgs in sent.items():
        for msg in msgs:
            rig.publish(key, msg)
    got = {key: subs[key].take(len(msgs)) for key, msgs in sent.items()}

    for key in sent:
        check_attachments(got[key], rig.gid(key), since)
    for want, msg in zip(sent[VEHICLE_ODOM], [r.msg for r in got[VEHICLE_ODOM]], strict=True):
        assert msg.__msgtype__ == "nav_msgs/msg/Odometry"
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (want.header.stamp.sec, 250_000_000)
        assert (msg.header.frame_id, msg.child_frame_id) == ("world_ned", "body_frd")
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        assert (p.x, p.y, p.z) == (want.pose.pose.position.x, -2.0, -10.5)
        assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.6, 0.8)
        assert msg.pose.covariance.tolist() == list(want.pose.covariance)
        assert msg.twist.covariance.tolist() == list(want.twist.covariance)
        v = msg.twist.twist.linear
        assert (v.x, v.y, v.z) == (0.5, want.twist.twist.linear.y, -1.0)
    for want, msg in zip(sent[VEHICLE_IMU], [r.msg for r in got[VEHICLE_IMU]], strict=True):
        w = msg.angular_velocity
        assert (w.x, w.y, w.z) == (want.angular_velocity.x, -0.002, 0.003)
        assert msg.linear_acceleration.z == -9.81
        assert msg.angular_velocity_covariance.tolist() == [0.2] * 9
    for want, msg in zip(sent[CAMERA_IMAGE], [r.msg for r in got[CAMERA_IMAGE]], strict=True):
        assert (msg.height, msg.width, msg.encoding, msg.step) == (16, 24, "mono8", 24)
        assert isinstance(msg.data, np.ndarray) and msg.data.tobytes() == want.data
    for sub in subs.values():
        sub.close()


def test_rig_reads_the_peer_as_a_camera_driver(rig: RigSide, peer: Path) -> None:
    """The other way: a peer publisher's token parses, and its samples decode with protocol.codec."""
    key = rn.data_key(0, rn.topic_name(CAMERA_IMAGE), "sensor_msgs/msg/Image")
    samples: queue.Queue[Any] = queue.Queue()
    sub = rig.session.declare_subscriber(key, samples.put)
    driver = ROS2Publisher("/rig/camera/image", "sensor_msgs/msg/Image", node_name="usb_cam", router_port=rig.port)
    try:
        assert driver.keyexpr == key
        matched = threading.Event()
        listener = driver.pub.declare_matching_listener(lambda s: matched.set() if s.matching else None)
        assert driver.pub.matching_status.matching or matched.wait(WAIT)
        listener.undeclare()

        tokens = [str(r.ok.key_expr) for r in rig.session.liveliness().get(rn.token_selector(0), timeout=WAIT)
                  if r.ok is not None]
        entities = [rn.parse_token(t) for t in tokens]
        pubs = [e for e in entities if e.kind == "MP"]
        assert [(e.node.name, e.topic, e.type_name, e.type_hash) for e in pubs] == [
            ("usb_cam", "/rig/camera/image", "sensor_msgs/msg/Image", rn.type_hash("sensor_msgs/msg/Image"))]
        assert any(e.kind == "NN" and e.node.name == "usb_cam" for e in entities)

        since = time.time_ns()
        frames = [image(i) for i in range(3)]
        header, stamp_ = get_message_class("std_msgs/msg/Header"), get_message_class("builtin_interfaces/msg/Time")
        for frame in frames:
            driver.publish(header=header(stamp=stamp_(sec=frame.header.stamp.sec, nanosec=5),
                                         frame_id="camera_optical"),
                           height=16, width=24, encoding="mono8", is_bigendian=0, step=24,
                           data=np.frombuffer(frame.data, dtype=np.uint8))
        received = [samples.get(timeout=WAIT) for _ in frames]
    finally:
        driver.close()
        sub.undeclare()

    decoded = [codec.decode(Image, s.payload.to_bytes()) for s in received]
    assert [(d.header.stamp.sec, d.encoding, d.data) for d in decoded] == [
        (f.header.stamp.sec, "mono8", f.data) for f in frames]
    attachments = [rn.unpack_attachment(s.attachment.to_bytes()) for s in received]
    # The peer counts from 0 where rmw_zenoh counts from 1; what the rig can rely on is +1 per sample.
    seqs = [a.sequence_number for a in attachments]
    assert seqs == list(range(seqs[0], seqs[0] + len(frames)))
    assert len({a.gid for a in attachments}) == 1
    assert since <= attachments[0].source_timestamp_ns <= attachments[-1].source_timestamp_ns <= time.time_ns()
