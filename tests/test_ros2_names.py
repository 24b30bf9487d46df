"""protocol.ros2_names: REP 2016 type hashes of protocol/msg and rmw_zenoh's key, token, QoS and
attachment encodings, checked against the values ROS 2 Jazzy ships and rmw_zenoh's documented examples."""

from __future__ import annotations

import re
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from protocol import ros2_names as rn
from protocol.definitions import all_types, registry
from protocol.topics import TOPICS

# RIHS01 hashes as ROS 2 Jazzy installs them (/opt/ros/jazzy/share/<pkg>/msg/<Type>.json, the
# "hashes" entry rosidl_generator_type_description writes), as `ros2 topic info -v` prints them.
JAZZY_SHIPPED = {
    "builtin_interfaces/msg/Time": "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
    "std_msgs/msg/Header": "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "geometry_msgs/msg/Point": "RIHS01_6963084842a9b04494d6b2941d11444708d892da2f4b09843b9c43f42a7f6881",
    "geometry_msgs/msg/Quaternion": "RIHS01_8a765f66778c8ff7c8ab94afcc590a2ed5325a1d9a076ffff38fbce36f458684",
    "geometry_msgs/msg/Vector3": "RIHS01_cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a2a1f37f7dbb0765d",
    "geometry_msgs/msg/Pose": "RIHS01_d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa",
    "geometry_msgs/msg/PoseWithCovariance":
        "RIHS01_9a7c0fd234b7f45c6098745ecccd773ca1085670e64107135397aee31c02e1bb",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/TwistWithCovariance":
        "RIHS01_49f574f033f095d8b6cd1beaca5ca7925e296e84af1716d16c89d38b059c8c18",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "rosgraph_msgs/msg/Clock": "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
    "sensor_msgs/msg/CameraInfo": "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    "sensor_msgs/msg/Image": "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/Imu": "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
    "sensor_msgs/msg/RegionOfInterest":
        "RIHS01_ad16bcba5f9131dcdba6fbded19f726f5440e3c513b4fb586dd3027eeed8abb1",
}
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # std_msgs/msg/String
STANDARD = [t for t in all_types() if not t.startswith("rig_msgs/")]
ZID = "aac3178e146ba6f1fc6e6a4085e77f21"


# --- type hashes -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(JAZZY_SHIPPED))
def test_standard_hashes_are_the_shipped_ones(name):
    assert rn.type_hash(name) == JAZZY_SHIPPED[name]


def test_issue_values():
    assert rn.type_hash("sensor_msgs/Image") == JAZZY_SHIPPED["sensor_msgs/msg/Image"]
    assert rn.type_hash("sensor_msgs/msg/Imu").startswith("RIHS01_7d9a00ff")
    assert rn.type_hash("nav_msgs/msg/Odometry").startswith("RIHS01_3cc97dc7")


def test_every_standard_type_matches_rosbags_jazzy_store():
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    assert set(STANDARD) <= set(jazzy.fielddefs)
    assert {t: rn.type_hash(t) for t in STANDARD} == {t: jazzy.hash_rihs01(t) for t in STANDARD}


def test_the_checked_in_hashes_are_what_rosbags_computes_now():
    from protocol import generate

    assert dict(rn.type_hashes()) == rn.computed_hashes()
    assert generate.HASHES_TARGET.read_text() == generate.render_hashes(), "run `python -m protocol.generate`"


def test_every_type_has_a_hash_rig_msgs_included():
    hashes = rn.type_hashes()
    assert set(hashes) == set(registry())
    assert any(t.startswith("rig_msgs/") for t in hashes)
    assert all(re.fullmatch(r"RIHS01_[0-9a-f]{64}", h) for h in hashes.values())
    assert len(set(hashes.values())) == len(hashes)


def test_protocol_definitions_register_into_the_jazzy_store():
    store = rn.jazzy_typestore()  # raises when a standard definition drifts from Jazzy's
    for name in all_types():
        assert store.hash_rihs01(name) == rn.type_hash(name)


def test_hash_follows_the_definition():
    assert rn.hashes_of({"std_msgs/msg/String": "string data"}) == {"std_msgs/msg/String": STRING_HASH}
    assert rn.hashes_of({"std_msgs/msg/String": "string text"})["std_msgs/msg/String"] != STRING_HASH
    with pytest.raises(KeyError):
        rn.type_hash("std_msgs/msg/String")


def test_dds_type_names():
    assert rn.dds_type_name("nav_msgs/msg/Odometry") == "nav_msgs::msg::dds_::Odometry_"
    assert rn.dds_type_name("rig_msgs/OpticalFlow") == "rig_msgs::msg::dds_::OpticalFlow_"
    for name in all_types():
        assert rn.ros_type_name(rn.dds_type_name(name)) == name
    with pytest.raises(ValueError):
        rn.ros_type_name("nav_msgs::msg::Odometry")


# --- names -------------------------------------------------------------------------------------


def test_node_names():
    assert rn.node_name("camera-renderer") == "camera_renderer"
    assert rn.node_name("vehicle-plant") == "vehicle_plant"
    assert rn.node_name("supervisor") == "supervisor"
    for bad in ("", "2d-camera", "a/b", "a b"):
        with pytest.raises(ValueError):
            rn.node_name(bad)


def test_topic_names():
    assert rn.topic_name("rig/vehicle/odom") == "/rig/vehicle/odom"
    assert rn.rig_key("/rig/vehicle/odom") == "rig/vehicle/odom"
    for t in TOPICS:
        if "*" in t.key:
            with pytest.raises(ValueError):
                rn.topic_name(t.key)
        else:
            assert rn.rig_key(rn.topic_name(t.key)) == t.key
    for bad in ("/rig/flow", "rig//flow", "rig/flow/", ""):
        with pytest.raises(ValueError):
            rn.topic_name(bad)
    with pytest.raises(ValueError):
        rn.rig_key("rig/flow")


def test_domain_id():
    assert rn.domain_id({}) == 0
    assert rn.domain_id({"ROS_DOMAIN_ID": ""}) == 0
    assert rn.domain_id({"ROS_DOMAIN_ID": " 42 "}) == 42
    assert rn.domain_id({"ROS_DOMAIN_ID": "42"}, configured=7) == 7
    assert rn.domain_id({}, configured=0) == 0
    for bad in ("-1", "x", "1.5"):
        with pytest.raises(ValueError):
            rn.domain_id({"ROS_DOMAIN_ID": bad})
    with pytest.raises(ValueError):
        rn.domain_id({}, configured=-3)


# --- data keys and tokens: docs/design.md's examples ----------------------------------------------


def test_data_keys():
    assert rn.data_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == (
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}")
    assert rn.data_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == (
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}")
    assert rn.data_key(3, rn.topic_name("rig/vehicle/odom"), "nav_msgs/msg/Odometry") == (
        "3/rig/vehicle/odom/nav_msgs::msg::dds_::Odometry_/" + JAZZY_SHIPPED["nav_msgs/msg/Odometry"])
    assert rn.data_key(0, "/rig/flow/", "rig_msgs/msg/OpticalFlow").startswith(
        "0/rig/flow/rig_msgs::msg::dds_::OpticalFlow_/RIHS01_")


def test_mangle():
    assert rn.mangle("") == "%"
    assert rn.mangle("/") == "%"
    assert rn.mangle("/rig/flow") == "%rig%flow"
    assert rn.demangle("%rig%flow") == "/rig/flow"


def test_node_token():
    node = rn.NodeId(2, ZID, 0, "listener")
    assert rn.node_token(node) == f"@ros2_lv/2/{ZID}/0/0/NN/%/%/listener"
    ns = rn.NodeId(0, ZID, 3, "camera_renderer", namespace="/lab/rig1", enclave="")
    assert rn.node_token(ns) == f"@ros2_lv/0/{ZID}/3/3/NN/%/%lab%rig1/camera_renderer"
    with pytest.raises(ValueError):
        rn.node_token(rn.NodeId(0, ZID, 0, "camera-renderer"))


def test_endpoint_tokens():
    listener = rn.NodeId(2, ZID, 0, "listener")
    sub = rn.endpoint_token(listener, 10, "MS", "/chatter", "std_msgs/msg/String", rn.Qos(depth=10), STRING_HASH)
    assert sub == (f"@ros2_lv/2/{ZID}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
                   f"{STRING_HASH}/::,10:,:,:,,")
    talker = rn.NodeId(2, "8b20917502ee955ac4476e0266340d5c", 0, "talker")
    pub = rn.endpoint_token(talker, 10, "MP", "/chatter", "std_msgs/msg/String", rn.Qos(depth=7), STRING_HASH)
    assert pub == ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                   f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
    plant = rn.NodeId(0, ZID, 1, rn.node_name("vehicle-plant"))
    odom = rn.endpoint_token(plant, 4, "MP", rn.topic_name("rig/vehicle/odom"), "nav_msgs/msg/Odometry",
                             rn.SENSOR_DATA_QOS)
    assert odom == (f"@ros2_lv/0/{ZID}/1/4/MP/%/%/vehicle_plant/%rig%vehicle%odom/nav_msgs::msg::dds_::Odometry_/"
                    f"{JAZZY_SHIPPED['nav_msgs/msg/Odometry']}/2::,5:,:,:,,")
    with pytest.raises(ValueError):
        rn.endpoint_token(plant, 4, "NN", "/rig/vehicle/odom", "nav_msgs/msg/Odometry")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        rn.endpoint_token(plant, 4, "MP", "rig/vehicle/odom", "nav_msgs/msg/Odometry")


def test_parse_token_inverts_the_builders():
    node = rn.NodeId(5, ZID, 2, "flow_estimator", namespace="/lab")
    assert rn.parse_token(rn.node_token(node)) == rn.Entity(node, 2, "NN")
    qos = rn.Qos(reliability=rn.Reliability.BEST_EFFORT, durability=rn.Durability.TRANSIENT_LOCAL, depth=1)
    token = rn.endpoint_token(node, 7, "MS", "/rig/camera/image", "sensor_msgs/msg/Image", qos)
    assert rn.parse_token(token) == rn.Entity(node, 7, "MS", "/rig/camera/image", "sensor_msgs/msg/Image",
                                              JAZZY_SHIPPED["sensor_msgs/msg/Image"], qos)
    for bad in (f"@ros2_lv/0/{ZID}/0/0/NN/%/%", f"rig/0/{ZID}/0/0/NN/%/%/x", f"@ros2_lv/0/{ZID}/0/0/XX/%/%/x",
                f"@ros2_lv/0/{ZID}/0/1/MP/%/%/x/%t", f"@ros2_lv/0/{ZID}/a/0/NN/%/%/x"):
        with pytest.raises(ValueError):
            rn.parse_token(bad)
    assert rn.token_selector(5) == "@ros2_lv/5/**"


# --- QoS ---------------------------------------------------------------------------------------


def test_qos_strings():
    assert rn.qos_string(rn.DEFAULT_QOS) == "::,:,:,:,,"
    assert rn.qos_string(rn.ROS_DEFAULT_QOS) == "::,10:,:,:,,"
    assert rn.qos_string(rn.SENSOR_DATA_QOS) == "2::,5:,:,:,,"
    keep_all = rn.Qos(durability=rn.Durability.TRANSIENT_LOCAL, history=rn.History.KEEP_ALL,
                      deadline=(1, 500), lifespan=(0, 20_000_000), lease=(3, 0))
    assert rn.qos_string(keep_all) == ":1:2,:1,500:0,20000000:,3,0"
    assert rn.parse_qos(":1:2,:1,500:0,20000000:,3,0") == keep_all
    for bad in ("", "::,:,:,:,", "::,:,:,:", "9::,:,:,:,,", "::,x:,:,:,,"):
        with pytest.raises(ValueError):
            rn.parse_qos(bad)


durations = st.tuples(st.integers(0, 2**40), st.integers(0, 999_999_999)) | st.just(rn.INFINITE)


@given(st.builds(rn.Qos, st.sampled_from(rn.Reliability), st.sampled_from(rn.Durability),
                 st.sampled_from(rn.History), st.integers(0, 10_000), durations, durations,
                 st.sampled_from(rn.Liveliness), durations))
def test_qos_string_round_trip(qos):
    text = rn.qos_string(qos)
    assert "/" not in text
    assert rn.parse_qos(text) == qos


# --- attachment --------------------------------------------------------------------------------


def test_attachment_layout():
    gid = bytes(range(16))
    data = rn.pack_attachment(1, 1_766_000_000_123_456_789, gid)
    assert len(data) == rn.ATTACHMENT_SIZE == 33
    assert data[:8] == (1).to_bytes(8, "little")
    assert data[8:16] == (1_766_000_000_123_456_789).to_bytes(8, "little")
    assert data[16] == 16
    assert data[17:] == gid
    assert rn.unpack_attachment(data) == rn.Attachment(1, 1_766_000_000_123_456_789, gid)


def test_attachment_errors():
    with pytest.raises(ValueError):
        rn.pack_attachment(1, 0, b"\x00" * 15)
    good = rn.pack_attachment(2, 3, b"\x01" * 16)
    with pytest.raises(ValueError):
        rn.unpack_attachment(good[:-1])
    with pytest.raises(ValueError):
        rn.unpack_attachment(good[:16] + b"\x0f" + good[17:])
    with pytest.raises(struct.error):
        rn.pack_attachment(2**63, 0, b"\x00" * 16)
