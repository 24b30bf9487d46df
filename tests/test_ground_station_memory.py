"""Ground-station memory: the Rerun file sink must not keep per-chunk state for a long run.

rerun's FileSink writes an RRD footer (a manifest of every chunk) at the end and keeps each chunk's
entry in memory until then: in a real-time hover that was ~20 MB a minute (docs/reliability.md). Long
runs stream DIR/ground.rrd without the footer; short ones keep it (services/ground_station/recording.py).
The ground station runs in a fresh interpreter, on the real node runtime and an in-memory bus, with a fast
batcher tick (RERUN_FLUSH_TICK_SECS, read when the recording stream is created) so that a few seconds
make as many chunks as minutes of a real run.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import rerun_bindings

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_time
from rig import wire
from rig.config import defaults
from rig.node import Node
from rig.services import setup_function as service_setup
from rig.transport import MemoryBus, MemoryHub
from rig.view import rerun_executable
from services.ground_station import node as ground_station_node
from services.ground_station.recording import FOOTER_MAX_S, open_recording
from tests.conftest import ROOT, rig_env


def rss_bytes() -> int:
    """Resident memory once glibc has given its arenas' free pages back (malloc_trim): what is still
    held, not what the allocator happens to keep after a burst."""
    with contextlib.suppress(OSError, AttributeError):  # not glibc: the allocator's noise stays in
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


class GroundStation:
    """The ground-station service on an in-memory bus; the test delivers by hand (no executor)."""

    def __init__(self, out: Path, duration: float) -> None:
        cfg = defaults()
        cfg["run"].update(clock="realtime", epoch_ns=time.time_ns(), out=str(out), duration=duration)
        self.node = Node("ground-station", cfg, MemoryBus(MemoryHub()), lockstep=False)
        service_setup("ground-station")(self.node)
        self.node.start()
        self.seq = 0

    def deliver(self, topic: str, msg: Any) -> None:
        self.seq += 1
        now = time.time_ns()
        self.node._now = max(self.node._now, now)
        self.node._deliver(topic, codec.encode(msg), wire.Meta("peer", self.seq, now))

    def step(self) -> None:
        """One round of what the ground station draws most: both odometries and a controller status."""
        stamp = to_time(time.time_ns())
        for topic, z in (("rig/deck/odom", 0.0), ("rig/vehicle/odom", -1.5)):
            odom = m.Odometry(header=m.Header(stamp=stamp))
            odom.pose.pose.position = m.Point(x=0.1, y=-0.2, z=z)
            self.deliver(topic, odom)
        self.deliver("rig/controller/status", m.ControllerStatus(
            header=m.Header(stamp=stamp), phase="hover", w_measured=m.Vector3(x=0.01, y=-0.02, z=0.1),
            w_setpoint=m.Vector3(z=0.1), u=m.Vector3(z=-9.0), position_estimate=m.Vector3(z=-1.5)))

    def close(self) -> None:
        self.node.close()


def rerun(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([rerun_executable(), *args], capture_output=True, text=True, timeout=120)


def num_chunks(rrd: Path) -> int:
    stats = rerun("rrd", "stats", str(rrd))
    assert stats.returncode == 0, stats.stderr[-2000:]
    return int(re.sub(r"\D", "", re.search(r"num_chunks = (.*)", stats.stdout).group(1)))


def measure_long_run(out: Path) -> dict[str, Any]:
    """The ground station streaming a long run into out/ground.rrd: RSS after warm-up and at the end
    (both flushed), and what it delivered. Run by the test in a fresh interpreter (__main__ below):
    the test process holds whatever earlier tests left (600 MB or more in a full `make test`), whose
    allocator noise would drown the figure."""
    streams: list[Any] = []

    def keep(*args: Any) -> Any:  # the service's own recording stream, to flush it before measuring
        rec, where = open_recording(*args)
        streams.append(rec)
        return rec, where

    ground_station_node.open_recording = keep
    gs = GroundStation(out, duration=600.0)
    rrd = out / "ground.rrd"
    t0 = time.monotonic()
    warm = None
    check_bytes = 5000 * 1700  # these chunks take 1.7-1.9 kB each in the file
    try:
        # Until the stream holds as many chunks as ~1 min of a real-time hover, for the per-chunk bound
        # below to mean something: the batcher made 2,300 to 13,600 of them in 12 s on this machine.
        # The file's size says when to count them (a count is a `rerun rrd stats` process).
        while True:
            gs.step()
            elapsed = time.monotonic() - t0
            if warm is None and elapsed > 1.5:
                streams[0].flush()
                warm = rss_bytes()
            if elapsed > 90.0:
                break
            if elapsed > 7.0 and rrd.exists() and rrd.stat().st_size >= check_bytes:
                if num_chunks(rrd) > 5000:
                    break
                check_bytes = int(rrd.stat().st_size * 1.3)
        # Flushed: this loop logs faster than the sink writes, and the backlog is not what is measured.
        streams[0].flush()
        end = rss_bytes()
        delivered = gs.node.stats_for("rig/controller/status").delivered
    finally:
        gs.close()
    return {"warm": warm, "end": end, "delivered": delivered}


def test_a_long_run_streams_the_ground_rrd_without_per_chunk_memory(tmp_path: Path) -> None:
    env = {**rig_env(), "RERUN_FLUSH_TICK_SECS": "0.002"}  # ~100 times the chunks per second of a real run
    proc = subprocess.run([sys.executable, "-m", "tests.test_ground_station_memory", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    warm, end, delivered = res["warm"], res["end"], res["delivered"]
    rrd = tmp_path / "ground.rrd"
    assert delivered > 1000, delivered
    assert not rerun_bindings.check_for_rrd_footer(str(rrd))
    chunks = num_chunks(rrd)
    assert chunks > 5000, chunks  # as many as ~1 min of a real-time hover
    # With the footer's manifest the sink kept 2.7-3.1 kB per chunk of these (+30 MB over ~10,000
    # chunks); streamed, 0.2-0.9 kB per chunk (the allocator's noise, no trend).
    assert end - warm < 1500 * chunks, f"RSS {warm >> 20} -> {end >> 20} MB over {chunks} chunks"
    verify = rerun("rrd", "verify", "--check-footers", "false", str(rrd))
    assert verify.returncode == 0, verify.stderr[-2000:]
    rows = rerun("rrd", "print", str(rrd))
    assert rows.returncode == 0 and "/plots/w_z/measured" in rows.stdout and "/world/vehicle" in rows.stdout


def test_a_short_run_keeps_the_rrd_footer(tmp_path: Path) -> None:
    assert defaults()["run"]["duration"] <= FOOTER_MAX_S  # the default run is a short one
    gs = GroundStation(tmp_path, duration=FOOTER_MAX_S)
    try:
        for _ in range(20):
            gs.step()
    finally:
        gs.close()
    rrd = tmp_path / "ground.rrd"
    assert rerun_bindings.check_for_rrd_footer(str(rrd))
    verify = rerun("rrd", "verify", str(rrd))
    assert verify.returncode == 0 and "verified without error" in verify.stdout + verify.stderr, verify.stderr


if __name__ == "__main__":
    print(json.dumps(measure_long_run(Path(sys.argv[1]))))
