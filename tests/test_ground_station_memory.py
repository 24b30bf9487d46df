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
from rig.config import defaults
from rig.runtime import wire
from rig.runtime.node import Node
from rig.runtime.transport import MemoryBus, MemoryHub
from rig.services import setup_function as service_setup
from rig.tools.view import rerun_executable
from services.ground_station import live as ground_station_live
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

    def go_live(self) -> None:
        """Run what the service queued for its executor (services.ground_station.node: start the
        thread that opens the Rerun recording; once open, switch to live logging) until it is live:
        the test has no executor thread, so it stands in for one."""
        rt = self.node._realtime_exec()
        deadline = time.monotonic() + 60.0
        while self.node._param_getter()["where"] == "opening":
            with rt._cv:
                left = deadline - time.monotonic()
                assert rt._cv.wait_for(lambda: bool(rt._heap), timeout=max(left, 0.0)), "Rerun not open in 60 s"
                actions = [entry[-1] for entry in sorted(rt._heap, key=lambda e: e[:3])]
                rt._heap.clear()
            for action in actions:
                action.fn()  # type: ignore[union-attr]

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


CHUNKS = 15000  # as many as several minutes of a real-time hover
PERIOD_S = 0.002  # one round of messages per batcher tick, as a run paces them (no backlog)


def measure_long_run(out: Path, seconds: float = 8.0) -> dict[str, Any]:
    """The ground station streaming a paced long run into out/ground.rrd: RSS after warm-up and at
    the end, both with the stream flushed, and what it delivered. Paced: a loop that logs as fast as
    it can builds a backlog in the batcher, whose high-water mark (tens of MB, kept by the allocator)
    drowns what is measured here; paced, 8 s make 30,000-50,000 chunks. Run by the test in a fresh
    interpreter (__main__ below), away from what earlier tests left in the test process."""
    streams: list[Any] = []

    def keep(*args: Any) -> Any:  # the service's own recording stream, to flush it before measuring
        rec, where = open_recording(*args)
        streams.append(rec)
        return rec, where

    ground_station_live.open_recording = keep
    gs = GroundStation(out, duration=600.0)
    gs.go_live()
    t0 = time.monotonic()
    due = t0
    warm = None
    try:
        while time.monotonic() - t0 < seconds:
            gs.step()
            if warm is None and time.monotonic() - t0 > 1.5:
                streams[0].flush()
                warm = rss_bytes()
            due += PERIOD_S
            ahead = due - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)  # the pace of the messages, not a synchronisation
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
    assert chunks > CHUNKS, chunks
    # Paced, 8 s (about 38,000 chunks): with the footer's manifest the sink kept 1.6 kB per chunk
    # (+58 MB); streamed, 50 B per chunk (+1 MB).
    assert end - warm < 500 * chunks, f"RSS {warm >> 20} -> {end >> 20} MB over {chunks} chunks"
    verify = rerun("rrd", "verify", "--check-footers", "false", str(rrd))
    assert verify.returncode == 0, verify.stderr[-2000:]
    rows = rerun("rrd", "print", str(rrd))
    assert rows.returncode == 0 and "/plots/w_z/measured" in rows.stdout and "/world/vehicle" in rows.stdout


def test_a_short_run_keeps_the_rrd_footer(tmp_path: Path) -> None:
    assert defaults()["run"]["duration"] <= FOOTER_MAX_S  # the default run is a short one
    gs = GroundStation(tmp_path, duration=FOOTER_MAX_S)
    gs.go_live()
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
