"""A run folder as a rosbag2 bag: metadata.yaml beside rig.mcap, as rosbag2 (Jazzy) writes it.

rosbag2 opens a folder through its metadata.yaml (rosbag2_cpp sequential_reader.cpp L86-136, which takes
the topics and their QoS from it, and the messages' topics from the MCAP channels); its mcap storage
plugin reads each channel's "offered_qos_profiles" and "topic_type_hash" metadata. The formats below are
those of ros2/rosbag2 branch jazzy (64717ee), metadata version 9:

- metadata.yaml (rosbag2_storage/include/rosbag2_storage/yaml.hpp L254-275, convert<BagMetadata>::encode):
  version, storage_identifier, duration, starting_time, message_count, topics_with_message_count,
  compression_format, compression_mode, relative_file_paths, files, custom_data, ros_distro, under the
  key rosbag2_bagfile_information (metadata_io.cpp L32-38).
- topic_metadata (yaml.hpp L105-123): name, type, serialization_format, offered_qos_profiles, and
  type_description_hash. From version 9 on, offered_qos_profiles is a YAML list (L114-120); before,
  a YAML string holding that list. Each profile (rosbag2_storage/src/rosbag2_storage/qos.cpp L151-165):
  history, depth, reliability, durability, deadline, lifespan, liveliness, liveliness_lease_duration,
  avoid_ros_namespace_conventions; from version 9 on the policies are rmw's names ("keep_last",
  "reliable", "volatile", "automatic": qos.cpp L45-127 and rmw/src/qos_string_conversions.c), before
  version 9 their integer values. The reader detects either form (qos.cpp L174-185).
- the MCAP channel metadata (rosbag2_storage_mcap/src/mcap_storage.cpp L933-938, create_topic):
  "offered_qos_profiles" = serialize_rclcpp_qos_vector(profiles) (qos.cpp L441-445: YAML::Dump of the
  list, version 9 by default, qos.hpp L83-85) and "topic_type_hash" = the RIHS01 hash; read back at
  mcap_storage.cpp L483-492.

The channels are the ROS 2 topic names ("/rig/vehicle/odom", rig.record.channel_names), as rosbag2
records them: the player creates a publisher for each name of metadata.yaml (rosbag2_transport
player.cpp L1094-1139), and `ros2 bag play --topics /rig/flow` compares the fully qualified names it is
given with the bag's exactly (player.cpp L366-375).
"""

from __future__ import annotations

import copy
import functools
import io
import logging
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from ruamel.yaml import YAML

from protocol.ros2_names import Durability, History, Liveliness, Qos, Reliability, topic_qos, type_hash
from rig.record.channel_names import channel_key

log = logging.getLogger("rig.record.rosbag2")

VERSION = 9  # rosbag2_storage/include/rosbag2_storage/bag_metadata.hpp (jazzy): BagMetadata::version
ROS_DISTRO = "jazzy"  # the format written; rosbag2 itself writes $ROS_DISTRO of the recording host
FILENAME = "metadata.yaml"
_RECORDING = re.compile(r"rig(?:\.(\d+))?\.mcap")

# rmw/src/qos_string_conversions.c (rmw_qos_*_policy_to_str); UNKNOWN is written "unknown" (qos.cpp L50-51).
_HISTORY = {History.SYSTEM_DEFAULT: "system_default", History.KEEP_LAST: "keep_last",
            History.KEEP_ALL: "keep_all", History.UNKNOWN: "unknown"}
_RELIABILITY = {Reliability.SYSTEM_DEFAULT: "system_default", Reliability.RELIABLE: "reliable",
                Reliability.BEST_EFFORT: "best_effort", Reliability.UNKNOWN: "unknown",
                Reliability.BEST_AVAILABLE: "best_available"}
_DURABILITY = {Durability.SYSTEM_DEFAULT: "system_default", Durability.TRANSIENT_LOCAL: "transient_local",
               Durability.VOLATILE: "volatile", Durability.UNKNOWN: "unknown",
               Durability.BEST_AVAILABLE: "best_available"}
_LIVELINESS = {Liveliness.SYSTEM_DEFAULT: "system_default", Liveliness.AUTOMATIC: "automatic",
               Liveliness.MANUAL_BY_TOPIC: "manual_by_topic", Liveliness.UNKNOWN: "unknown",
               Liveliness.BEST_AVAILABLE: "best_available"}


def _dump(data: Any, nested_lists: bool = True) -> str:
    """Block YAML in yaml-cpp's layout: rosbag2's key order, lists inside a mapping indented by 2.
    The rig's documents (names, types, counts) take a direct emitter with ruamel.yaml's output
    (tests/test_rosbag2_metadata_emit.py); anything it is not sure of goes to ruamel.yaml (about
    3 ms a document: a latency sweep writes a dozen per run)."""
    lines: list[str] = []
    if _emit(data, 0, nested_lists, lines):
        return "\n".join(lines) + "\n"
    return _dump_ruamel(data, nested_lists)


class _Unsure(Exception):
    pass


_PLAIN = re.compile(r"[A-Za-z_/][A-Za-z0-9_./-]*")
_RESOLVED = {"y", "yes", "n", "no", "true", "false", "on", "off", "null"}  # YAML 1.1 and 1.2 words


def _scalar(v: Any) -> str:
    if v is None:
        return "~"
    if v is True or v is False:
        return "true" if v else "false"
    if type(v) is int:
        return str(v)
    if type(v) is list and not v:
        return "[]"
    if type(v) is dict and not v:
        return "{}"
    if type(v) is str:
        if v == "":
            return "''"
        if _PLAIN.fullmatch(v) and v.lower() not in _RESOLVED:
            return v
    raise _Unsure


def _block(v: Any) -> bool:
    return (type(v) is dict or type(v) is list) and len(v) > 0


def _emit(data: Any, indent: int, nested_lists: bool, out: list[str]) -> bool:
    """Lines of `data` (a dict, or with nested_lists=False a list of dicts) into `out`; False when
    something in it needs ruamel.yaml."""
    try:
        if type(data) is dict and data:
            _mapping(data, indent, "", out)
        elif type(data) is list and data and not nested_lists:
            _sequence(data, indent, indent + 2, out)
        else:
            return False
    except _Unsure:
        return False
    return True


def _mapping(d: dict[Any, Any], indent: int, first: str, out: list[str]) -> None:
    """A block mapping at `indent`; its first line starts with `first` (a sequence's dash) if given."""
    pad = " " * indent
    for k, v in d.items():
        if type(k) is not str or not _PLAIN.fullmatch(k):
            raise _Unsure
        lead, first = first or pad, ""
        if type(v) is dict and v:
            out.append(f"{lead}{k}:")
            _mapping(v, indent + 2, "", out)
        elif type(v) is list and v:
            out.append(f"{lead}{k}:")
            _sequence(v, indent + 2, indent + 4, out)
        else:
            out.append(f"{lead}{k}: {_scalar(v)}")


def _sequence(items: list[Any], dash_at: int, content_at: int, out: list[str]) -> None:
    """A block sequence: dashes at column dash_at, an item's mapping at content_at (= dash_at + 2)."""
    head = " " * dash_at + "- "
    for v in items:
        if type(v) is dict and v:
            _mapping(v, content_at, head, out)
        elif _block(v):
            raise _Unsure  # a list in a list: ruamel.yaml's layout of those is its own
        else:
            out.append(f"{head}{_scalar(v)}")


def _dump_ruamel(data: Any, nested_lists: bool) -> str:
    y = YAML()  # round trip: keeps the key order
    y.default_flow_style = False
    y.width = 4096
    if nested_lists:
        y.indent(mapping=2, sequence=4, offset=2)
    else:  # a top-level list, as in the channels' offered_qos_profiles
        y.indent(mapping=2, sequence=2, offset=0)
    y.representer.add_representer(type(None), lambda r, _v: r.represent_scalar("tag:yaml.org,2002:null", "~"))
    out = io.StringIO()
    y.dump(data, out)
    return out.getvalue()


def qos_profile(qos: Qos) -> dict[str, Any]:
    """One offered QoS profile in metadata version 9's form (qos.cpp L151-165)."""
    return {
        "history": _HISTORY[qos.history],
        "depth": qos.depth,
        "reliability": _RELIABILITY[qos.reliability],
        "durability": _DURABILITY[qos.durability],
        "deadline": {"sec": qos.deadline[0], "nsec": qos.deadline[1]},
        "lifespan": {"sec": qos.lifespan[0], "nsec": qos.lifespan[1]},
        "liveliness": _LIVELINESS[qos.liveliness],
        "liveliness_lease_duration": {"sec": qos.lease[0], "nsec": qos.lease[1]},
        "avoid_ros_namespace_conventions": False,
    }


def channel_metadata(key: str, msgtype: str) -> dict[str, str]:
    """The MCAP channel metadata rosbag2's mcap plugin writes (mcap_storage.cpp L935-938): the rig's one
    publisher's offered QoS as a YAML string, and the type hash."""
    return {"offered_qos_profiles": _dump([qos_profile(topic_qos(key))], nested_lists=False),
            "topic_type_hash": _hash_or_empty(msgtype)}


def _hash_or_empty(msgtype: str) -> str:
    try:
        return type_hash(msgtype)
    except KeyError:  # not a packaged type: rosbag2 writes an empty hash when it has none
        return ""


def recordings(run_dir: Path) -> list[Path]:
    """rig.mcap, then the files of restarted recorders (rig.1.mcap, rig.2.mcap, ...), in that order."""
    if not run_dir.is_dir():
        return []
    found = [(int(m[1] or 0), p) for p in run_dir.iterdir() if (m := _RECORDING.fullmatch(p.name))]
    return [p for _k, p in sorted(found)]


@dataclass
class _Topic:
    name: str
    type: str
    encoding: str
    metadata: dict[str, str]
    count: int = 0


@dataclass
class FileStats:
    """One MCAP file as rosbag2 summarises it: per-channel message counts and the log-time span."""

    path: Path
    topics: dict[str, _Topic] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    complete: bool = True  # False: no summary (a killed recorder), counted up to the damaged tail

    @property
    def count(self) -> int:
        return sum(t.count for t in self.topics.values())


def file_stats(path: Path) -> FileStats:
    """Counts from the summary's statistics; a file without one is scanned up to its first bad record."""
    stats = FileStats(path)
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # no footer or a damaged summary: a truncated file
            summary = None
        if summary is not None and summary.statistics is not None:
            st = summary.statistics
            for cid, ch in sorted(summary.channels.items()):
                schema = summary.schemas.get(ch.schema_id)
                stats.topics[ch.topic] = _Topic(ch.topic, schema.name if schema else "", ch.message_encoding,
                                                dict(ch.metadata), st.channel_message_counts.get(cid, 0))
            if st.message_count:
                stats.start_ns, stats.end_ns = st.message_start_time, st.message_end_time
            return stats
    stats.complete = False
    schemas: dict[int, str] = {}
    channels: dict[int, _Topic] = {}
    lo, hi = 2**64, -1
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True, record_size_limit=1 << 30).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel) and rec.id not in channels:
                    channels[rec.id] = stats.topics.setdefault(rec.topic, _Topic(
                        rec.topic, schemas.get(rec.schema_id, ""), rec.message_encoding, dict(rec.metadata)))
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    channels[rec.channel_id].count += 1
                    lo, hi = min(lo, rec.log_time), max(hi, rec.log_time)
        except Exception as exc:  # the damaged tail: what came before it counts
            log.info("%s: read up to a damaged record (%s)", path, exc)
    if hi >= 0:
        stats.start_ns, stats.end_ns = lo, hi
    return stats


@functools.lru_cache(maxsize=64)
def _parsed(text: str) -> Any:
    """A channel's offered_qos_profiles (the rig's topics share a handful of them)."""
    return YAML(typ="safe").load(text)


def _topic_metadata(t: _Topic) -> dict[str, Any]:
    qos = t.metadata.get("offered_qos_profiles")
    profiles = copy.deepcopy(_parsed(qos)) if qos else [qos_profile(topic_qos(channel_key(t.name)))]
    digest = t.metadata.get("topic_type_hash")
    if digest is None:  # a recording from before the channels carried it
        digest = _hash_or_empty(t.type)
    return {"name": t.name, "type": t.type, "serialization_format": t.encoding,
            "offered_qos_profiles": profiles, "type_description_hash": digest}


def bag_metadata(files: Iterable[FileStats]) -> dict[str, Any]:
    """The rosbag2_bagfile_information of a bag made of `files` (in play order)."""
    files = list(files)
    topics: dict[str, dict[str, Any]] = {}
    for fs in files:
        for t in fs.topics.values():
            entry = topics.get(t.name)
            if entry is None:
                topics[t.name] = {"topic_metadata": _topic_metadata(t), "message_count": t.count}
            else:
                entry["message_count"] += t.count
    spans = [(fs.start_ns, fs.end_ns) for fs in files if fs.count]
    start = min((s for s, _e in spans), default=0)
    end = max((e for _s, e in spans), default=0)
    return {
        "version": VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": end - start},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(fs.count for fs in files),
        "topics_with_message_count": [topics[name] for name in sorted(topics)],
        "compression_format": "",  # chunk compression inside the MCAP is not rosbag2 compression
        "compression_mode": "",
        "relative_file_paths": [fs.path.name for fs in files],
        "files": [{"path": fs.path.name,
                   "starting_time": {"nanoseconds_since_epoch": fs.start_ns},
                   "duration": {"nanoseconds": fs.end_ns - fs.start_ns},
                   "message_count": fs.count} for fs in files],
        "custom_data": None,  # rosbag2 writes `~` when no --custom-data was given
        "ros_distro": ROS_DISTRO,
    }


def write(run_dir: Path) -> Path | None:
    """Write RUN_DIR/metadata.yaml for the folder's recordings (none: nothing written, None returned)."""
    files = recordings(run_dir)
    if not files:
        return None
    stats = [file_stats(p) for p in files]
    for fs in stats:
        if not fs.complete:
            log.warning("%s has no summary (recorder killed?): metadata.yaml counts its %d readable messages",
                        fs.path, fs.count)
    path = run_dir / FILENAME
    tmp = path.with_name(FILENAME + ".tmp")
    try:
        tmp.write_text(_dump({"rosbag2_bagfile_information": bag_metadata(stats)}))
    except OSError:
        tmp.unlink(missing_ok=True)  # (a full disk: no half-written file left behind)
        raise
    tmp.replace(path)
    return path


def write_quietly(run_dir: Path) -> Path | None:
    """write(), logging instead of raising: a bag index must not fail the recorder or the run."""
    try:
        return write(run_dir)
    except Exception:
        log.exception("could not write %s", run_dir / FILENAME)
        return None
