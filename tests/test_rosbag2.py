"""A run folder is a rosbag2 bag: rosbags opens it, its topics carry the rig's types, hashes and QoS, and
its counts are the MCAP's; a killed recorder's file is listed with what can be read of it."""

from __future__ import annotations

import shutil
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.metadata import parse_qos
from ruamel.yaml import YAML

from protocol.ros2_names import INFINITE, SENSOR_DATA_QOS, topic_qos, type_hash
from protocol.topics import REJECTED, topic_for
from rig.record import rosbag2_metadata
from rig.record.analysis import records
from rig.record.channel_names import channel_key, channel_name
from rig.record.mcap_tools import recover
from tests.conftest import ROOT, rig_cmd, run_rig

# convert<BagMetadata>::encode and convert<TopicMetadata>::encode, rosbag2 jazzy (rosbag2_storage/yaml.hpp)
BAG_KEYS = ["version", "storage_identifier", "duration", "starting_time", "message_count",
            "topics_with_message_count", "compression_format", "compression_mode", "relative_file_paths", "files",
            "custom_data", "ros_distro"]
TOPIC_KEYS = ["name", "type", "serialization_format", "offered_qos_profiles", "type_description_hash"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bag") / "run"
    proc = run_rig(out, "--duration", "3", "--set", "scenario.land_at=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def mcap_counts(path: Path) -> Counter[str]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    return Counter({ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                    for cid, ch in summary.channels.items()})


def load_yaml(path: Path) -> dict[str, Any]:
    return YAML(typ="safe").load(path.read_text())["rosbag2_bagfile_information"]


def expected_qos(key: str) -> tuple[int, ...]:
    q = topic_qos(key)
    return (int(q.history), q.depth, int(q.reliability), int(q.durability), int(q.liveliness))


def as_tuple(qos: Qos) -> tuple[int, ...]:
    """rosbags' reading of a profile, in rmw's enum values (rosbags' enums have them too)."""
    return (qos.history.value, qos.depth, qos.reliability.value, qos.durability.value, qos.liveliness.value)


def test_rosbags_opens_the_run_folder_with_the_mcaps_counts(run_dir: Path) -> None:
    counts = mcap_counts(run_dir / "rig.mcap")
    with Reader(run_dir) as bag:
        got = {c.topic: c for c in bag.connections}
        assert set(got) == set(counts)
        assert {t: c.msgcount for t, c in got.items()} == dict(counts)
        assert bag.message_count == sum(counts.values())
        read = Counter(conn.topic for conn, _t, _raw in bag.messages())
    assert read == counts
    # the ROS 2 names, as rosbag2 records them: `ros2 bag play --topics /rig/flow` selects them
    assert all(t.startswith("/rig/") for t in counts), sorted(counts)
    for key in ("rig/vehicle/odom", "rig/vehicle/imu", "rig/camera/image", "rig/flow", "rig/control/thrust"):
        assert counts["/" + key] > 0, key


def test_each_topic_has_its_type_hash_and_qos(run_dir: Path) -> None:
    with Reader(run_dir) as bag:
        for conn in bag.connections:
            key = channel_key(conn.topic)
            msgtype = "rig_msgs/msg/Rejected" if key == REJECTED else topic_for(key).type
            assert conn.msgtype == msgtype, conn.topic
            assert conn.digest == type_hash(msgtype), conn.topic
            assert conn.ext.serialization_format == "cdr"
            profiles = conn.ext.offered_qos_profiles
            assert [as_tuple(q) for q in profiles] == [expected_qos(key)], conn.topic
            assert (profiles[0].deadline.sec, profiles[0].deadline.nsec) == INFINITE


def test_mcap_channels_carry_rosbag2s_channel_metadata(run_dir: Path) -> None:
    with open(run_dir / "rig.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.channels
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        assert ch.metadata["topic_type_hash"] == type_hash(schema.name), ch.topic
        # A YAML string holding the list, as serialize_rclcpp_qos_vector writes it (rosbags parses it so too).
        text = ch.metadata["offered_qos_profiles"]
        assert text.startswith("- history: keep_last\n")
        assert [as_tuple(q) for q in parse_qos(text)] == [expected_qos(channel_key(ch.topic))], ch.topic


def test_metadata_yaml_is_rosbag2_jazzy_version_9(run_dir: Path) -> None:
    meta = load_yaml(run_dir / "metadata.yaml")
    assert list(meta) == BAG_KEYS
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["rig.mcap"]
    assert [f["path"] for f in meta["files"]] == ["rig.mcap"]
    assert meta["files"][0]["message_count"] == meta["message_count"]
    assert meta["compression_format"] == "" and meta["compression_mode"] == ""
    assert meta["custom_data"] is None and meta["ros_distro"] == "jazzy"
    with open(run_dir / "rig.mcap", "rb") as f:
        st = make_reader(f).get_summary().statistics
    assert meta["starting_time"] == {"nanoseconds_since_epoch": st.message_start_time}
    assert meta["duration"] == {"nanoseconds": st.message_end_time - st.message_start_time}
    for entry in meta["topics_with_message_count"]:
        assert list(entry["topic_metadata"]) == TOPIC_KEYS
        assert isinstance(entry["topic_metadata"]["offered_qos_profiles"], list)  # version 9: a list, no string


def test_qos_names_are_rmws(tmp_path: Path) -> None:
    q = parse_qos([rosbag2_metadata.qos_profile(SENSOR_DATA_QOS)])[0]
    assert (q.history, q.depth, q.reliability, q.durability, q.liveliness) == (
        QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE, QosLiveliness.AUTOMATIC)


def test_a_killed_recorders_file_is_listed_with_its_readable_messages(run_dir: Path, tmp_path: Path) -> None:
    """rig.mcap cut mid-file (no summary, as a SIGKILL leaves it), then rig.1.mcap of the restarted recorder."""
    whole = (run_dir / "rig.mcap").read_bytes()
    (tmp_path / "rig.mcap").write_bytes(whole[: len(whole) // 2])
    shutil.copy(run_dir / "rig.mcap", tmp_path / "rig.1.mcap")
    assert rosbag2_metadata.write(tmp_path) == tmp_path / "metadata.yaml"
    meta = load_yaml(tmp_path / "metadata.yaml")
    assert meta["relative_file_paths"] == ["rig.mcap", "rig.1.mcap"]
    readable = Counter(channel_name(r.topic) for r in records(tmp_path / "rig.mcap"))
    assert 0 < sum(readable.values()) < sum(mcap_counts(run_dir / "rig.mcap").values())
    assert meta["files"][0]["message_count"] == sum(readable.values())
    assert meta["files"][0]["message_count"] == recover(tmp_path / "rig.mcap", tmp_path / "fixed.mcap")
    total = readable + mcap_counts(run_dir / "rig.mcap")
    assert {e["topic_metadata"]["name"]: e["message_count"] for e in meta["topics_with_message_count"]} == total
    assert meta["message_count"] == sum(total.values())
    # The truncated file's channels carry their rosbag2 metadata too (they come before its messages).
    for e in meta["topics_with_message_count"]:
        assert e["topic_metadata"]["type_description_hash"].startswith("RIHS01_")


def test_a_folder_without_recordings_gets_no_metadata(tmp_path: Path) -> None:
    assert rosbag2_metadata.write(tmp_path) is None
    assert not (tmp_path / "metadata.yaml").exists()


def test_rig_mcap_bag_writes_the_metadata_of_a_folder(run_dir: Path, tmp_path: Path) -> None:
    """`rig mcap bag DIR` (an older run, or a recovered rig.mcap put back) writes what the run wrote."""
    shutil.copy(run_dir / "rig.mcap", tmp_path / "rig.mcap")
    res = subprocess.run(rig_cmd("mcap", "bag", str(tmp_path)), capture_output=True, text=True, timeout=60,
                         cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "metadata.yaml").read_text() == (run_dir / "metadata.yaml").read_text()
    (tmp_path / "empty").mkdir()
    res = subprocess.run(rig_cmd("mcap", "bag", str(tmp_path / "empty")), capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert res.returncode == 1 and "no rig*.mcap" in res.stderr
