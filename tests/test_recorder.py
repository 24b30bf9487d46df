"""The recording: rerun's MCAP checker accepts it, rosbags and mcap_ros2 decode every message."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from rig.record.channel_names import channel_key
from tests.conftest import run_rig


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "run"
    proc = run_rig(out, "--duration", "3", "--set", "scenario.land_at=1", "--set", "flow.noise=0.01")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out / "rig.mcap"


def test_rerun_mcap_check_accepts_the_recording(recording: Path) -> None:
    rerun = shutil.which("rerun") or str(Path(__import__("sys").executable).parent / "rerun")
    res = subprocess.run([rerun, "mcap", "check", "--full", str(recording)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "rig/vehicle/odom" in res.stdout and "ros2_timestamp" in res.stdout
    lines = [ln for ln in res.stdout.splitlines() if "/rig/" in ln]
    assert lines and all(ln.split()[0] == "ok" for ln in lines), res.stdout


def test_every_message_decodes_with_rosbags_and_mcap_ros2(recording: Path) -> None:
    store = get_typestore(Stores.EMPTY)
    counts: dict[str, int] = {}
    with open(recording, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
            text = schema.data.decode()
            if "Header header" in text:
                assert "MSG: builtin_interfaces/Time" in text  # every dependent definition is carried
            types = get_types_from_msg(text, schema.name)
            store.register(types)
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            via_rosbags = store.deserialize_cdr(message.data, schema.name)
            if hasattr(decoded, "header"):
                assert via_rosbags.header.stamp.sec == decoded.header.stamp.sec
                assert via_rosbags.header.stamp.nanosec == decoded.header.stamp.nanosec
                assert via_rosbags.header.frame_id == decoded.header.frame_id
            counts[channel_key(channel.topic)] = counts.get(channel_key(channel.topic), 0) + 1
    for topic in ("rig/vehicle/odom", "rig/vehicle/imu", "rig/deck/odom", "rig/flow", "rig/control/thrust",
                  "rig/controller/status", "rig/events", "rig/links", "rig/clock"):
        assert counts.get(topic, 0) > 0, topic


def test_metadata_holds_config_versions_and_seed(recording: Path) -> None:
    with open(recording, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    cfg = json.loads(meta["config"]["json"])
    assert cfg["run"]["duration"] == 3.0
    assert meta["run"]["seed"] == str(cfg["run"]["seed"])
    assert meta["versions"]["eclipse-zenoh"].startswith("1.")


def test_frames_are_declared(recording: Path) -> None:
    from rig.record.analysis import messages

    assert {o.header.frame_id for o in messages(recording, "rig/vehicle/odom")} == {"world_ned"}
    assert {o.child_frame_id for o in messages(recording, "rig/vehicle/odom")} == {"body_frd"}
    assert {i.header.frame_id for i in messages(recording, "rig/vehicle/imu")} == {"body_frd"}
    assert {f.header.frame_id for f in messages(recording, "rig/flow")} == {"world_ned"}
