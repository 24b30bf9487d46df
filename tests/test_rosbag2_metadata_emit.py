"""metadata.yaml and the channels' QoS strings: the direct emitter writes what ruamel.yaml writes, byte
for byte, and leaves to ruamel.yaml whatever it is not sure of."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from protocol import definitions
from protocol.ros2_names import topic_qos
from protocol.topics import TOPICS
from rig.record import rosbag2_metadata as r
from rig.record.rosbag2_metadata import FileStats, _Topic

RECORDED = [t for t in TOPICS if "*" not in t.key]  # the lockstep patterns are never a channel


def bag_doc(n_files: int) -> dict[str, Any]:
    files = []
    for i in range(n_files):
        fs = FileStats(Path(f"rig.{i}.mcap" if i else "rig.mcap"), start_ns=10**9 * i, end_ns=10**9 * i + 123)
        for k, t in enumerate(RECORDED):
            name = "/" + t.key
            fs.topics[name] = _Topic(name, t.type, "cdr", r.channel_metadata(t.key, t.type), count=k * i)
        files.append(fs)
    return {"rosbag2_bagfile_information": r.bag_metadata(files)}


@pytest.mark.parametrize("n_files", [0, 1, 3])
def test_bag_metadata_is_ruamels_byte_for_byte(n_files: int) -> None:
    doc = bag_doc(n_files)
    assert r._emit(doc, 0, True, [])  # the direct path, not the fallback
    assert r._dump(doc) == r._dump_ruamel(doc, True)


def test_every_topics_qos_string_is_ruamels() -> None:
    for t in TOPICS:
        profiles = [r.qos_profile(topic_qos(t.key))]
        assert r._emit(profiles, 0, False, [])
        assert r._dump(profiles, nested_lists=False) == r._dump_ruamel(profiles, False), t.key
        assert r.channel_metadata(t.key, t.type)["topic_type_hash"] in {"", *map(r.type_hash, definitions.all_types())}


@pytest.mark.parametrize("value", ["", "a b", "x: y", "1.5", "12", "yes", "No", "true", "null", "~", ".inf",
                                   "-x", "#c", "rig/vehicle/odom", "/rig/lockstep/step/*", "RIHS01_ab", "ümlaut",
                                   "a\nb", 7, -3, True, None])
def test_scalars_the_emitter_takes_are_written_as_ruamel_writes_them(value: Any) -> None:
    doc = {"k": value, "l": [value], "m": [{"n": value}]}
    assert r._dump(doc) == r._dump_ruamel(doc, True)


@pytest.mark.parametrize("doc", [{"k": 1.5}, {"k": [[1, 2]]}, {"k": "a b"}, {"k": "yes"}, {"a b": 1}, {}, []])
def test_what_the_emitter_is_not_sure_of_goes_to_ruamel(doc: Any) -> None:
    assert not r._emit(doc, 0, True, [])
