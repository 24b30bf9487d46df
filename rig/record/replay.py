"""`rig replay`: re-publish a recording, into a running rig or into a new rig that replaces a service.

The replayed messages come from a node named "replay" (a pseudo-service, `services.replay` in the
config) whose schedule timer fires at the recorded publication times, and which publishes every
recorded payload unchanged (original header stamps) with its original sequence number.

`--replace SERVICE` starts a new rig from the recorded config (MCAP metadata "config") with only
SERVICE, the recorder and the replay node, and replays every recorded topic SERVICE subscribes to
(its declared inputs in the recorded config) except what SERVICE itself publishes. In lockstep
the replay node comes first in the lockstep order (its declared rank 0), so the clock master steps it like any
producer: SERVICE gets the recorded inputs at the recorded sim times, shaped by the recorded links,
and its output is reproduced (byte for byte for a deterministic service).

Without --replace the replay node joins the rig running at zenoh.endpoint and publishes on the wall
clock (at --speed), as an external, unmanaged publisher.
"""

from __future__ import annotations

import itertools
import json
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from protocol import codec
from protocol import messages as m
from protocol.interface import applies
from protocol.topics import BY_KEY, CLOCK, GROUND_ALL, LINKS, LOCKSTEP_ALL, topic_for
from rig.record.channel_names import channel_filter, channel_key
from rig.runtime import clock
from rig.runtime.transport import key_matches
from rig.services import interface, is_runtime_topic, lockstep_order, publishers_of

NAME = "replay"
# Never replayed by default: the rig's own plumbing (clock, link reports, commands and answers).
PLUMBING = (LOCKSTEP_ALL, CLOCK, LINKS, GROUND_ALL)


@dataclass(frozen=True, slots=True)
class Recorded:
    topic: str
    log_ns: int
    seq: int
    data: bytes


# ------------------------------------------------------------------ reading the recording
def recorded_config(mcap: Path) -> dict[str, Any]:
    with open(mcap, "rb") as f:
        for meta in make_reader(f).iter_metadata():
            if meta.name == "config":
                return json.loads(meta.metadata["json"])
    raise ValueError(f"{mcap}: no 'config' metadata record (not written by the rig recorder?)")


def recorded_topics(mcap: Path) -> list[str]:
    with open(mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        raise ValueError(f"{mcap}: no summary (truncated? try `rig mcap recover`)")
    return sorted({channel_key(ch.topic) for ch in summary.channels.values()})


def end_ns(mcap: Path, topics: list[str]) -> int:
    """The last publication time of `topics` in the recording (0 when none)."""
    last = 0
    with open(mcap, "rb") as f:
        for _schema, _channel, msg in make_reader(f).iter_messages(topics=channel_filter(topics), log_time_order=False):
            last = max(last, msg.log_time)
    return last


def load(mcap: Path, topics: list[str], skip: tuple[str, ...] = ()) -> list[Recorded]:
    """The recorded messages of `topics` (none published by a service in `skip`), in publication order.

    Equal publication times are ordered as the lockstep master ordered them: by the publishing
    service's declared lockstep rank (producers first), then as recorded."""
    rank = {name: i for i, name in enumerate(lockstep_order())}
    rows: list[tuple[int, int, int, Recorded]] = []
    with open(mcap, "rb") as f:
        stream = make_reader(f).iter_messages(topics=channel_filter(topics), log_time_order=False)
        for i, (_schema, channel, msg) in enumerate(stream):
            key = channel_key(channel.topic)
            if any(_published_by(key, msg.data, s) for s in skip):
                continue
            rows.append((msg.log_time, _rank(key, rank), i, Recorded(key, msg.log_time, msg.sequence, msg.data)))
    rows.sort(key=lambda r: r[:3])
    return [r[3] for r in rows]


def _rank(topic: str, rank: dict[str, int]) -> int:
    """The lockstep rank of a topic's publisher (its declared one; shared topics after every service)."""
    pubs = [] if is_runtime_topic(topic) else [rank[p] for p in publishers_of(topic) if p in rank]
    return min(pubs) if pubs else len(rank)


def _published_by(topic: str, payload: bytes, service: str) -> bool:
    """Whether this message came from `service`: its declared output, or on a shared topic (rig/events,
    ...) its source field."""
    entry = BY_KEY.get(topic)
    if entry is None or not is_runtime_topic(topic):
        return entry is not None and service in publishers_of(topic)
    cls = m.message_class(entry.type)
    if not any(f.name == "source" for f in cls.__msgdef__.fields):
        return False
    try:
        return codec.decode(cls, payload).source == service
    except codec.DecodeError:
        return False


# ------------------------------------------------------------------ planning a --replace run
def consumed_topics(cfg: dict[str, Any], service: str) -> list[str]:
    """What `service` subscribes to in this config: its declared inputs that apply to it."""
    return sorted(i.topic for i in interface(service).inputs if applies(i.when, cfg) and not i.raw)


def replace_plan(recorded: dict[str, Any], mcap: Path, services: list[str],
                 topics: list[str] | None = None) -> list[str]:
    """Topics to replay so that `services` run against the recording."""
    present = set(recorded_topics(mcap))
    if topics:
        wanted = set(topics)
    else:
        wanted = set()
        for s in services:
            wanted |= set(consumed_topics(recorded, s))
    own = _own_topics(services)
    return sorted(t for t in wanted & present if t not in own and not _plumbing(t))


def overlay(base: dict[str, Any], recorded: dict[str, Any]) -> dict[str, Any]:
    """`base` (today's defaults) with every recorded value whose key still exists: a recording
    made before a key was added or removed still gives a valid config."""
    for key, value in recorded.items():
        if key not in base:
            continue
        if isinstance(base[key], dict) and isinstance(value, dict):
            overlay(base[key], value)
        else:
            base[key] = value
    return base


def replace_config(recorded: dict[str, Any], mcap: Path, services: list[str], topics: list[str],
                   out: Path, speed: float = 1.0) -> dict[str, Any]:
    """The config of the new rig: the recorded one with only `services`, the recorder and the replay
    node, which comes first in lockstep.order (it produces every input)."""
    from rig.config_schema import SERVICES

    replaceable = [n for n in SERVICES if interface(n).replaceable]
    for s in services:
        if s not in replaceable:
            raise ValueError(f"--replace: cannot replace {s!r} (services: {', '.join(replaceable)})")
    cfg = json.loads(json.dumps(recorded))
    for name in SERVICES:
        cfg["services"][name]["enabled"] = name in (*services, "recorder", NAME)
    cfg["services"][NAME]["restart"] = "never"
    cfg.get("lockstep", {}).pop("order", None)  # recorded before the order came from the declarations
    origin = int(recorded["run"].get("epoch_ns") or 0)
    lockstep = cfg["run"]["clock"] == "lockstep"
    cfg["replay"] = {"file": str(Path(mcap).resolve()), "topics": list(topics), "skip_source": ",".join(services),
                     "origin_ns": origin, "speed": 1.0 if lockstep else speed}
    cfg["run"]["out"] = str(out)
    cfg["run"]["epoch_ns"] = 0
    # Until the recording ends: 1 us past its last message in lockstep, a second more in real time.
    # The replayed inputs and the replaced services' recorded outputs (never the wall-clock
    # stamped messages a non-participant may have left in a lockstep recording).
    own = sorted(_own_topics(services))
    span = (end_ns(mcap, [*topics, *own]) - origin) / 1e9
    cfg["run"]["duration"] = span + 1e-6 if lockstep else span / speed + 1.0
    return cfg


def _plumbing(topic: str) -> bool:
    return any(key_matches(p, topic) for p in PLUMBING)


# ------------------------------------------------------------------ the replay node
def setup(node: Any) -> threading.Event:
    """The "replay" pseudo-service: publishes the recorded messages at their recorded times."""
    rc = node.cfg["replay"]
    mcap = Path(rc["file"])
    skip = tuple(s for s in rc["skip_source"].split(",") if s)
    recs = load(mcap, list(rc["topics"]), skip)
    speed = 1.0 if node.lockstep else float(rc["speed"])
    origin = int(rc["origin_ns"])
    groups: list[list[Recorded]] = []
    times: list[int] = []
    for r in recs:
        t = node.epoch_ns + round((r.log_ns - origin) / speed)
        if times and t == times[-1]:
            groups[-1].append(r)
        else:
            times.append(t)
            groups.append([r])
    pubs = {t: node.publisher(t) for t in sorted({r.topic for r in recs})}
    keep_seq = {t: _increasing([r.seq for r in recs if r.topic == t]) for t in pubs}
    state = {"next": 0, "published": 0}
    done = threading.Event()

    def fire() -> None:
        for r in groups[state["next"]]:
            pub = pubs[r.topic]
            if keep_seq[r.topic]:
                pub.seq = r.seq - 1  # the original sequence number: link shaping hashes it
            pub.publish_raw(r.data)
            state["published"] += 1
        state["next"] += 1
        if state["next"] == len(groups):
            done.set()

    node.schedule("schedule", times, fire)
    if not groups:
        done.set()
    node.log.info("replaying %d messages of %s from %s", len(recs), ", ".join(pubs), mcap)
    node.on_params(lambda: {"file": str(mcap), "topics": sorted(pubs), "messages": len(recs), **state})
    return done


def _own_topics(services: list[str]) -> set[str]:
    return {t.key for t in BY_KEY.values() if not is_runtime_topic(t.key) and publishers_of(t.key) & set(services)}


def _increasing(seqs: list[int]) -> bool:
    return all(b > a for a, b in itertools.pairwise(seqs)) and (not seqs or seqs[0] > 0)


# ------------------------------------------------------------------ into a running rig
def replay_into(cfg: dict[str, Any], mcap: Path, topics: list[str] | None, speed: float,
                lead_s: float = 0.5) -> int:
    """Publish the recording into the rig at zenoh.endpoint, on the wall clock; returns the count."""
    from rig.runtime.node import Node
    from rig.runtime.transport import open_bus

    present = recorded_topics(mcap)
    chosen = [t for t in present if (t in topics if topics else not _plumbing(t) and t in BY_KEY)]
    for t in topics or []:
        topic_for(t)  # unknown topics fail here, with the list of known ones
    recs = load(mcap, chosen)
    if not recs:
        return 0
    run = json.loads(json.dumps(cfg))
    run["run"]["clock"] = "realtime"
    run["run"]["clock_offset_ns"] = 0  # started by hand beside a running rig: its own reading of the clock
    run["replay"] = {"file": str(mcap), "topics": chosen, "skip_source": "", "origin_ns": recs[0].log_ns,
                     "speed": speed}
    bus = open_bus(run)
    try:
        # The replay's time 0 once the session is open (that takes a while on a loaded machine): the
        # schedule skips what is already past, so an earlier origin could skip the whole recording.
        run["run"]["epoch_ns"] = clock.now_ns() + round(lead_s * 1e9)
        node = Node(NAME, run, bus, lockstep=False)
        done = setup(node)  # set once every message is out
        node.start()
        node.run_realtime(done)
        return len(recs)
    finally:
        bus.close()
