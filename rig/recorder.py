"""The recorder service: every rig topic into DIR/rig.mcap.

Schemas are ros2msg with every dependent definition (builtin_interfaces/Time included), messages
are the CDR payloads exactly as published, chunks are zstd and closed at least every
recorder.chunk_seconds (wall time), so a SIGKILL loses at most that much. Metadata records hold
the resolved config, package versions and the seed. log_time and publish_time are the
publication time carried by the runtime header (sim time in lockstep).
"""

from __future__ import annotations

import ctypes
import json
import logging
import threading
import time
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType

from protocol import definitions
from protocol.topics import topic_for
from rig import wire
from rig.mcap_tools import ChunkedWriter
from rig.transport import key_matches

log = logging.getLogger("rig.recorder")

PACKAGES = ("flowdeck-rig", "eclipse-zenoh", "mcap", "mcap-ros2-support", "numpy",
            "opencv-python-headless", "rerun-sdk")


M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter
MMAP_THRESHOLD = 64 * 1024  # below an image payload (320x240 mono8: 77 kB)
TRIM_SECONDS = 5.0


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


class McapRecorder:
    """Thread-safe MCAP writer keyed by topic."""

    def __init__(self, path: Path, cfg: dict[str, Any]) -> None:
        rc = cfg["recorder"]
        self.path = path
        self.exclude = list(rc["exclude"])
        self._excluded: dict[str, bool] = {}
        self.chunk_seconds = float(rc["chunk_seconds"])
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
        self.counts: dict[str, int] = {}
        self.last_seq: dict[tuple[str, str], int] = {}
        self.skipped: dict[str, int] = {}
        self._closed = False
        self._seen = threading.Condition(self._lock)
        self._writer.add_metadata("config", {"json": json.dumps(cfg, sort_keys=True)})
        self._writer.add_metadata("versions", versions())
        self._writer.add_metadata("run", {"seed": str(cfg["run"]["seed"]), "clock": cfg["run"]["clock"]})
        self._writer.flush()

    def _channel(self, key: str) -> int | None:
        ch = self._channels.get(key)
        if ch is not None:
            return ch
        try:
            msgtype = topic_for(key).type
        except KeyError:
            return None
        sid = self._schemas.get(msgtype)
        if sid is None:
            sid = self._writer.register_schema(msgtype, "ros2msg",
                                               definitions.schema_text(msgtype).encode())
            self._schemas[msgtype] = sid
        ch = self._writer.register_channel(key, "cdr", sid)
        self._channels[key] = ch
        return ch

    def excluded(self, key: str) -> bool:
        hit = self._excluded.get(key)
        if hit is None:
            hit = self._excluded[key] = any(key_matches(p, key) for p in self.exclude)
        return hit

    def write(self, key: str, payload: bytes, att: bytes | None, recv_ns: int) -> None:
        if self.excluded(key):
            return
        meta = wire.unpack(att)
        pub_ns = meta.pub_ns if meta is not None else recv_ns
        seq = meta.seq if meta is not None else 0
        with self._lock:
            if self._closed:
                return
            ch = self._channel(key)
            if ch is None:
                self.skipped[key] = self.skipped.get(key, 0) + 1
                return
            self._writer.add_message(ch, log_time=max(pub_ns, 0), data=payload,
                                     publish_time=max(pub_ns, 0), sequence=seq & 0xFFFFFFFF)
            self.counts[key] = self.counts.get(key, 0) + 1
            if meta is not None:
                self.last_seq[(key, meta.src)] = max(seq, self.last_seq.get((key, meta.src), 0))
            self._dirty = True
            self._seen.notify_all()

    def tick(self) -> None:
        """Close the open chunk once it is chunk_seconds old (called a few times a second)."""
        with self._lock:
            if not self._closed and self._dirty and time.monotonic() - self._last_flush >= self.chunk_seconds:
                self._writer.flush()
                self._file.flush()
                self._dirty = False
                self._last_flush = time.monotonic()

    def wait_for(self, expected: dict[tuple[str, str], int], timeout: float) -> list[str]:
        """Wait until every (topic, src) has reached its expected seq; return what is missing."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                missing = [f"{t} from {s}: {self.last_seq.get((t, s), 0)}/{q}"
                           for (t, s), q in expected.items()
                           if not any(key_matches(p, t) for p in self.exclude)
                           and self.last_seq.get((t, s), 0) < q]
                left = deadline - time.monotonic()
                if not missing or left <= 0:
                    return missing
                self._seen.wait(min(left, 0.1))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()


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
        rec.write(key, payload, att, time.time_ns())

    def on_query(params: str, payload: bytes | None) -> bytes:
        req = json.loads(payload or b"{}")
        expected = {(t, s): int(q) for t, s, q in req.get("expect", [])}
        missing = rec.wait_for(expected, float(req.get("timeout", 10.0)))
        if req.get("close"):
            rec.close()
        return json.dumps({"ok": not missing, "missing": missing, "counts": rec.counts}).encode()

    node.bus.subscribe("rig/**", on_data)
    node.bus.queryable("rig/recorder/flush", on_query)
    announce = [k > 0]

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

    node.timer(10.0, tick)
    node.on_shutdown(rec.close)
    node.recorder = rec  # in-process mode reaches it directly
