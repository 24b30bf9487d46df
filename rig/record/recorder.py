"""The recorder service: every rig topic into DIR/rig.mcap.

Schemas are ros2msg with every dependent definition (builtin_interfaces/Time included), channels carry
rosbag2's metadata (offered_qos_profiles, topic_type_hash) and the folder gets rosbag2's metadata.yaml
when the file is closed (rig.record.rosbag2_metadata), messages
are the CDR payloads exactly as published, chunks are zstd and closed at least every
recorder.chunk_seconds (wall time), so a SIGKILL loses at most that much. Metadata records hold
the resolved config, package versions and the seed. log_time and publish_time are the
publication time carried by the runtime header (sim time in lockstep).

Every payload is decoded with its topic's schema before it is written (rosbags' rule included: at
most 3 bytes after the message), except those the in-process runtime encoded itself from a typed
message of the topic's type (rig.runtime.wire.Encoded: the in-memory bus only; anything from Zenoh,
a pipe or a raw publication is checked). One that does not decode, or whose topic is not in the table, goes
raw into the `rig/rejected` channel (rig_msgs/Rejected: topic, publisher, seq, reason), so the typed
channels hold only messages every ROS 2 reader decodes, and nothing is lost.

Messages pass a reorder buffer before the chunk: they are written in (log time, topic, publisher,
seq) order once the newest log time seen is `hold` past them, so that messages with equal log times
(diagnostics of several services at one sim instant) are written in the same order in every run of
a lockstep config, whatever their arrival order. The hold is 2 x lockstep.window of sim time in
lockstep (the most a service can run ahead of another), recorder.reorder_seconds in real time; a
message never waits longer than the wall-clock bound (recorder.chunk_seconds in real time, 10 times
that in lockstep), nor beyond recorder.chunk_bytes of held payloads.

A full disk stops the recording, never the rig: once the file system holds less than
run.min_free_mb, the recorder writes a `recorder.stopped` event into the file, finishes it (the
reserve is for that: the last chunk and the summary) and drops what comes after, counted; a write that
fails anyway (another process filled the disk) stops it the same way, with the file left as the
complete chunks before it (`rig mcap recover`). The event goes to the rig too, and the summary lists
the run as incomplete.
"""

from __future__ import annotations

import contextlib
import ctypes
import heapq
import json
import logging
import threading
import time
from collections import deque
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType

from protocol import codec, definitions
from protocol import messages as m
from protocol.stamps import to_time
from protocol.topics import ALL, EVENTS, RECORDER_FLUSH, REJECTED, topic_for
from rig.record import rosbag2_metadata
from rig.record.channel_names import channel_name
from rig.record.disk_space import STOPPED_METADATA, free_bytes
from rig.record.mcap_tools import ChunkedWriter
from rig.runtime import clock, wire
from rig.runtime.transport import key_matches

log = logging.getLogger("rig.recorder")

PACKAGES = ("flowdeck-rig", "eclipse-zenoh", "mcap", "mcap-ros2-support", "numpy",
            "opencv-python-headless", "rerun-sdk")


M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter
MMAP_THRESHOLD = 64 * 1024  # below an image payload (320x240 mono8: 77 kB)
TRIM_SECONDS = 5.0
REJECTED = REJECTED
DETAIL_CHARS = 300  # of the decoder's message kept in a Rejected record


class HeapKeeper:
    """The recorder process's malloc (glibc only; a no-op elsewhere), see docs/reliability.md, section 6.

    glibc raises its mmap threshold to the size of every mmapped block that is freed (up to
    32 MB): after the first chunk, the chunk-sized buffers allocated and freed every chunk (the
    chunk, the zstd output: about a MB each) came from the heap arenas, between Zenoh's buffers
    and the 77 kB image payloads, and the arenas grew with each burst, their free space never
    given back (mallinfo2: 6 MB in use, 30-45 MB free). Here the threshold stays at 64 kB, so those
    buffers and the image payloads (referenced by ChunkedWriter until their chunk is written) are
    mapped and unmapped, and malloc_trim every TRIM_SECONDS gives the arenas' free pages back
    after a burst."""

    def __init__(self, trim_seconds: float = TRIM_SECONDS) -> None:
        self.trim_seconds = trim_seconds
        self._next_trim = time.monotonic() + trim_seconds
        try:
            libc: Any = ctypes.CDLL(None)
            libc.gnu_get_libc_version  # noqa: B018 - glibc only
            libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
            libc.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            libc = None
        self._libc = libc
        self.active = libc is not None and bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD))

    def tick(self) -> None:
        if self.active and time.monotonic() >= self._next_trim:
            self._libc.malloc_trim(0)
            self._next_trim = time.monotonic() + self.trim_seconds


def versions() -> dict[str, str]:
    out = {}
    for pkg in PACKAGES:
        try:
            out[pkg] = importlib_metadata.version(pkg)
        except importlib_metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


MAX_STAMP_NS = (2**31 - 1) * 1_000_000_000  # builtin_interfaces/Time holds an int32 of seconds
MAX_U64 = 2**64 - 1


def check_payload(msgtype: str, payload: bytes) -> tuple[str, str] | None:
    """(reason, detail) when `payload` is not a `msgtype` message as ROS 2 readers decode it: the
    codec refuses it (reason decode), or more than 3 bytes follow the message (reason size: rosbags
    refuses those, alignment padding being at most 3)."""
    try:
        msg = codec.decode(msgtype, payload)
        size = len(codec.encode(msg))
    except Exception as exc:  # DecodeError, or anything else a hostile payload makes the codec raise
        return "decode", str(exc)[:DETAIL_CHARS]
    if len(payload) > size + 3:
        return "size", f"{len(payload) - size} bytes after the {size}-byte message"
    return None


class McapRecorder:
    """Thread-safe MCAP writer keyed by topic (see the module docstring for rig/rejected and the
    reorder buffer)."""

    def __init__(self, path: Path, cfg: dict[str, Any]) -> None:
        rc = cfg["recorder"]
        self.path = path
        self.exclude = list(rc["exclude"])
        self._routes: dict[str, tuple[bool, str | None]] = {}  # key -> (excluded, message type)
        self.chunk_seconds = float(rc["chunk_seconds"])
        self.lockstep = cfg["run"]["clock"] == "lockstep"
        if self.lockstep:
            self.hold_ns = round(2 * float(cfg["lockstep"]["window"]) * 1e9)
            self.max_wait_s = 10 * self.chunk_seconds
        else:
            self.hold_ns = round(float(rc["reorder_seconds"]) * 1e9)
            self.max_wait_s = self.chunk_seconds
        self.max_held_bytes = int(rc["chunk_bytes"])
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}[rc["compression"]]
        self._file: BinaryIO = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = ChunkedWriter(self._file, chunk_size=int(rc["chunk_bytes"]), compression=compression)
        self._writer.start(profile="ros2", library="flowdeck-rig")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._dirty = False
        self.counts: dict[str, int] = {}  # messages written per channel (rig/rejected included)
        self.rejected: dict[tuple[str, str], int] = {}  # (topic, reason) -> payloads sent to rig/rejected
        self.last_seq: dict[tuple[str, str], int] = {}
        # Reorder buffer: (log time, channel topic, publisher, seq, data, channel id, publish time,
        # sequence) in a heap; arrivals (monotonic s, log time) in arrival order for the wall bound.
        self._held: list[tuple[int, str, str, int, bytes, int, int, int]] = []
        self._held_bytes = 0
        self._arrivals: deque[tuple[float, int]] = deque()
        self._newest = -(2**63)
        self._closed = False
        self._seen = threading.Condition(self._lock)
        self._waiting = 0  # threads in wait_for: a write notifies only when there is one
        self.min_free = int(float(cfg["run"]["min_free_mb"]) * 2**20)
        self.stopped: dict[str, Any] | None = None  # why and when the recording stopped (a full disk)
        self.dropped = 0  # messages that came after the stop
        self._sim_now = 0  # lockstep: the newest log time of a stepped publisher
        self._writer.add_metadata("config", {"json": json.dumps(cfg, sort_keys=True)})
        self._writer.add_metadata("versions", versions())
        self._writer.add_metadata("run", {"seed": str(cfg["run"]["seed"]), "clock": cfg["run"]["clock"]})
        self._writer.flush()

    def _channel(self, key: str, msgtype: str) -> int:
        ch = self._channels.get(key)
        if ch is not None:
            return ch
        sid = self._schemas.get(msgtype)
        if sid is None:
            sid = self._writer.register_schema(msgtype, "ros2msg",
                                               definitions.schema_text(msgtype).encode())
            self._schemas[msgtype] = sid
        ch = self._writer.register_channel(channel_name(key), "cdr", sid,
                                          rosbag2_metadata.channel_metadata(key, msgtype))
        self._channels[key] = ch
        return ch

    def _route(self, key: str) -> tuple[bool, str | None]:
        """(excluded by recorder.exclude, the topic's message type or None off the table), kept per key."""
        try:
            msgtype: str | None = topic_for(key).type
        except KeyError:
            msgtype = None
        route = self._routes[key] = (any(key_matches(p, key) for p in self.exclude), msgtype)
        return route

    def write(self, key: str, payload: bytes, att: bytes | None, recv_ns: int) -> None:
        skip, msgtype = self._routes.get(key) or self._route(key)
        if skip:
            return
        meta = wire.unpack(att, key)
        if meta is not None:
            src, seq, pub_ns = meta.src, meta.seq, meta.pub_ns
        else:
            src, seq, pub_ns = "", 0, recv_ns
        log_time = pub_ns if 0 <= pub_ns <= MAX_U64 else min(max(pub_ns, 0), MAX_U64)
        if msgtype is None:
            bad: tuple[str, str] | None = ("unknown-topic", "")
        elif type(payload) is wire.Encoded:
            bad = None  # encoded in this process from a message of the topic's type (Publisher.publish)
        else:
            bad = check_payload(msgtype, payload)
        channel_key, data = key, payload
        if bad is not None:  # decoded here, outside the lock (the check is the costly part)
            channel_key = REJECTED
            data = codec.encode(m.Rejected(
                header=m.Header(stamp=to_time(min(log_time, MAX_STAMP_NS))), topic=key, type=msgtype or "",
                publisher=src, seq=seq & 0xFFFFFFFFFFFFFFFF, reason=bad[0], detail=bad[1], data=payload))
        with self._lock:
            if self._closed:
                if self.stopped is not None:
                    self.dropped += 1
                    if meta is not None and seq > self.last_seq.get((key, src), 0):
                        self.last_seq[(key, src)] = seq  # (a flush waits for it all the same)
                return
            try:
                ch = self._channel(channel_key, msgtype if bad is None else "rig_msgs/msg/Rejected")  # type: ignore[arg-type]  # (msgtype is known here: bad is None only for a topic of the table)
                if meta is not None and meta.managed and log_time > self._sim_now:
                    self._sim_now = log_time  # (lockstep: the clock master's time, not a wall-clock publisher's)
                if bad is not None:
                    self.rejected[(key, bad[0])] = self.rejected.get((key, bad[0]), 0) + 1
                else:
                    # Only messages that decode move the release point; in real time not past the arrival
                    # (a publisher's clock ahead of this host's must not release what is still arriving).
                    t = log_time if self.lockstep else min(log_time, recv_ns)
                    if t > self._newest:
                        self._newest = t
                held = self._held
                heapq.heappush(held, (log_time, channel_key, src, seq, data, ch, log_time, seq & 0xFFFFFFFF))
                self._held_bytes += len(data)
                self._arrivals.append((time.monotonic(), log_time))
                if held[0][0] <= self._newest - self.hold_ns or self._held_bytes > self.max_held_bytes:
                    self._release(self._newest - self.hold_ns)
                if meta is not None:
                    last = self.last_seq
                    k = (key, src)
                    if seq > last.get(k, 0):
                        last[k] = seq
                if self._waiting:
                    self._seen.notify_all()
            except OSError as exc:
                self._stop_after_error(exc)

    def _release(self, upto: int) -> None:
        """Write the held messages with log time <= upto, and the oldest beyond the byte bound (lock held)."""
        held = self._held
        while held and (held[0][0] <= upto or self._held_bytes > self.max_held_bytes):
            log_time, channel_key, _src, _seq, data, ch, publish_time, sequence = heapq.heappop(held)
            self._held_bytes -= len(data)
            self._writer.add_message(ch, log_time=log_time, data=data, publish_time=publish_time,
                                     sequence=sequence)
            self.counts[channel_key] = self.counts.get(channel_key, 0) + 1
            self._dirty = True

    def _release_waited(self) -> None:
        """Write what has waited longer than max_wait_s of wall time, and everything before it (lock held)."""
        limit = time.monotonic() - self.max_wait_s
        upto = None
        arrivals = self._arrivals
        while arrivals and arrivals[0][0] <= limit:
            t = arrivals.popleft()[1]
            upto = t if upto is None else max(upto, t)
        if upto is not None:
            self._release(upto)

    def tick(self) -> None:
        """Close the open chunk once it is chunk_seconds old (called a few times a second); stop at
        run.min_free_mb."""
        with self._lock:
            if self._closed:
                return
            try:
                if self.min_free > 0:
                    free = free_bytes(self.path.parent)
                    if free < self.min_free:
                        self._stop(f"disk full: {free / 2**20:.1f} MB free in {self.path.parent}, below "
                                   f"run.min_free_mb = {self.min_free / 2**20:g}", free_mb=round(free / 2**20, 1))
                        return
                self._release_waited()
                if self._dirty and time.monotonic() - self._last_flush >= self.chunk_seconds:
                    self._writer.flush()
                    self._file.flush()
                    self._dirty = False
                    self._last_flush = time.monotonic()
            except OSError as exc:
                self._stop_after_error(exc)

    def _stop(self, reason: str, **data: Any) -> None:
        """Stop the recording with the file finished: the event that says why, what is held, the summary
        (lock held)."""
        self.stopped = {"reason": reason, "at_ns": clock.now_ns(), "file_finished": True, **data}
        stamp = self._sim_now if self.lockstep else clock.now_ns()
        ev = m.Event(header=m.Header(stamp=to_time(min(max(stamp, 0), MAX_STAMP_NS))), source="recorder", level=40,
                     code="recorder.stopped", text=f"recording stopped: {reason}",
                     data=[m.KeyValue(key=k, value=str(v)) for k, v in data.items()])
        try:
            self._release(2**64)
            # For the summary (rig.record.summary.recording_state): found without reading the messages.
            self._writer.add_metadata(STOPPED_METADATA, {"reason": reason, "stamp_ns": str(max(stamp, 0))})
            ch = self._channel(EVENTS, "rig_msgs/msg/Event")
            self._writer.add_message(ch, log_time=max(stamp, 0), data=codec.encode(ev), publish_time=max(stamp, 0),
                                     sequence=0)
            self.counts[EVENTS] = self.counts.get(EVENTS, 0) + 1
            self._writer.finish()
            self._file.close()
        except OSError as exc:
            self.stopped["file_finished"] = False
            self.stopped["reason"] += f"; finishing the file failed too ({exc})"
        self._end_recording()
        log.error("%s (%s)", ev.text, self.path)

    def _stop_after_error(self, exc: OSError) -> None:
        """A write failed (the disk filled faster than the reserve, an I/O error): stop recording, and leave
        the file as its complete chunks (lock held). The service goes on."""
        self.stopped = {"reason": f"write failed: {exc}", "at_ns": clock.now_ns(), "file_finished": False}
        self._end_recording()
        log.error("recording stopped: %s (%s: `rig mcap recover` keeps its complete chunks)", exc, self.path)

    def _end_recording(self) -> None:
        """After a stop: nothing held, nothing more written, the file closed (lock held)."""
        self._closed = True
        self._held.clear()
        self._held_bytes = 0
        with contextlib.suppress(OSError):  # (closed already when it was finished)
            self._file.close()

    def wait_for(self, expected: dict[tuple[str, str], int], timeout: float) -> list[str]:
        """Wait until every (topic, src) has reached its expected seq; return what is missing."""
        deadline = time.monotonic() + timeout
        with self._lock:
            self._waiting += 1
            try:
                while True:
                    missing = [f"{t} from {s}: {self.last_seq.get((t, s), 0)}/{q}"
                               for (t, s), q in expected.items()
                               if not any(key_matches(p, t) for p in self.exclude)
                               and self.last_seq.get((t, s), 0) < q]
                    left = deadline - time.monotonic()
                    if not missing or left <= 0:
                        return missing
                    self._seen.wait(min(left, 0.1))
            finally:
                self._waiting -= 1

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            try:
                free = free_bytes(self.path.parent) if self.min_free > 0 else self.min_free
                if free < self.min_free:
                    self._stop(f"disk full at the end: {free / 2**20:.1f} MB free in "
                               f"{self.path.parent}, below run.min_free_mb = {self.min_free / 2**20:g}")
                    return
                self._closed = True
                self._release(2**64)
                self._writer.finish()
                self._file.close()
            except OSError as exc:
                self._stop_after_error(exc)


def setup(node: Any) -> None:
    """Recorder as a rig service: raw subscription to rig/**, flush/close through a queryable."""
    heap = HeapKeeper()
    if not heap.active:
        log.info("malloc not tuned (not glibc)")
    out = Path(node.cfg["run"]["out"])
    out.mkdir(parents=True, exist_ok=True)
    path = out / "rig.mcap"
    k = 0
    while path.exists():  # a restarted recorder never overwrites what its predecessor wrote
        k += 1
        path = out / f"rig.{k}.mcap"
    rec = McapRecorder(path, node.cfg)

    def on_data(key: str, payload: bytes, att: bytes | None) -> None:
        rec.write(key, payload, att, clock.now_ns())

    def close() -> None:
        rec.close()
        rosbag2_metadata.write_quietly(out)  # the folder is a rosbag2 bag (docs/ros2.md)

    def on_query(params: str, payload: bytes | None) -> bytes:
        req = json.loads(payload or b"{}")
        expected = {(t, s): int(q) for t, s, q in req.get("expect", [])}
        missing = rec.wait_for(expected, float(req.get("timeout", 10.0)))
        if req.get("close"):
            close()
        return json.dumps({"ok": not missing, "missing": missing, "counts": rec.counts}).encode()

    node.bus.subscribe(ALL, on_data)
    node.bus.queryable(RECORDER_FLUSH, on_query)
    announce = [k > 0]
    told = [False]

    def tick() -> None:
        if announce[0]:
            # A predecessor in this run died (the supervisor deletes old recordings at the start):
            # say so in the recording, whose events of the restart itself were published before
            # this recorder listened.
            announce[0] = False
            prev = "rig.mcap" if k == 1 else f"rig.{k - 1}.mcap"
            node.event("recorder.continued", f"{prev} was not closed (recorder killed?): recording continues "
                       f"in {path.name}; `rig mcap recover {prev} FIXED.mcap` keeps its complete chunks",
                       level=30, previous=prev, file=path.name)
        rec.tick()
        heap.tick()
        if rec.stopped is not None and not told[0]:
            told[0] = True
            node.event("recorder.stopped", f"recording stopped: {rec.stopped['reason']}; the rig goes on, "
                       "unrecorded", level=40, file=path.name,
                       file_finished=rec.stopped["file_finished"], reason=rec.stopped["reason"])

    node.timer("tick", tick)
    node.on_shutdown(close)
    node.recorder = rec  # in-process mode reaches it directly
