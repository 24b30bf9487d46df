"""A disk that fills during a run (run.min_free_mb): the recorder finishes rig.mcap and stops, the ground
station closes ground.rrd, the rig flies on, the summary and `rig up`'s exit status (4) say the recording
is incomplete. Before, the recorder died at ENOSPC, the supervisor's restart of it raised OSError on its
own list of pids, and the whole rig went down under a hovering vehicle."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from protocol import codec
from protocol import messages as m
from protocol.topics import CONTROLLER_STATUS, EVENTS, VEHICLE_ODOM
from rig.config import defaults
from rig.record.analysis import messages
from rig.record.disk_space import STOPPED_METADATA, free_bytes
from rig.record.recorder import McapRecorder
from rig.runtime import wire
from rig.runtime.ros2_graph import zenoh_key
from tests.conftest import ROOT, RigProcess, run_rig, summary

EXIT_RECORDING_STOPPED = 4


def _payload(i: int) -> tuple[bytes, bytes]:
    msg = m.OpticalFlow(header=m.Header(stamp=m.Time(sec=1 + i // 10, nanosec=(i % 10) * 100_000_000)),
                        w=m.Vector3(x=0.1, y=0.0, z=0.3), quality=1.0)
    return codec.encode(msg), wire.attach("flow-estimator", "rig/flow", i + 1, (10 + i) * 100_000_000)


def _metadata(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {md.name: md.metadata for md in make_reader(f).iter_metadata()}


def test_below_the_reserve_the_recorder_finishes_its_file_and_drops_the_rest(tmp_path: Path) -> None:
    cfg = defaults()
    cfg["run"]["clock"] = "realtime"
    path = tmp_path / "rig.mcap"
    rec = McapRecorder(path, cfg)
    for i in range(20):
        rec.write("rig/flow", *_payload(i), (10 + i) * 100_000_000)
    rec.tick()
    assert rec.stopped is None  # the machine's disk has more than the default 100 MB
    rec.min_free = free_bytes(tmp_path) + 2**30  # as if the disk were 1 GB short of the reserve
    rec.tick()
    assert rec.stopped is not None and rec.stopped["file_finished"], rec.stopped
    assert "disk full" in rec.stopped["reason"] and "run.min_free_mb" in rec.stopped["reason"], rec.stopped
    for i in range(20, 30):
        rec.write("rig/flow", *_payload(i), (10 + i) * 100_000_000)
    assert rec.dropped == 10
    assert rec.wait_for({("rig/flow", "flow-estimator"): 30}, 1.0) == []  # a flush does not wait for them
    rec.close()  # (already closed: nothing more)
    # A finished file that every reader takes: the 20 messages, the event, the metadata record.
    flows = list(messages(path, "rig/flow"))
    assert len(flows) == 20
    events = list(messages(path, EVENTS))
    assert [(e.code, e.source, e.level) for e in events] == [("recorder.stopped", "recorder", 40)], events
    assert STOPPED_METADATA in _metadata(path)
    with open(path, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 21


PROBE = textwrap.dedent("""
    import os, resource, sys
    from pathlib import Path
    from protocol import codec, messages as m
    from rig.config import defaults
    from rig.record.recorder import McapRecorder
    from rig.runtime import wire
    cfg = defaults(); cfg["run"]["clock"] = "realtime"; cfg["recorder"]["chunk_bytes"] = 100_000
    rec = McapRecorder(Path(sys.argv[1]), cfg)
    resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))  # writes past 300 kB fail (EFBIG)
    for i in range(200):
        img = m.Image(header=m.Header(frame_id="camera"), height=100, width=100, encoding="mono8", step=100,
                      data=os.urandom(10_000))  # (incompressible: the file grows by the payloads)
        rec.write("rig/camera/image", codec.encode(img), wire.attach("camera-renderer", "rig/camera/image", i + 1,
                  10**9 + i * 10**8), 10**9 + i * 10**8)
        rec.tick()
    rec.close()
    print(rec.stopped["reason"] if rec.stopped else "", rec.stopped and rec.stopped["file_finished"], rec.dropped)
""")


def test_a_write_that_fails_stops_the_recording_not_the_recorder(tmp_path: Path) -> None:
    """The disk refuses a write before the reserve is reached (another process filled it): the recorder
    stops recording and goes on; the file keeps its complete chunks (`rig mcap recover`)."""
    from rig.record.mcap_tools import recover

    path = tmp_path / "rig.mcap"
    proc = subprocess.run([sys.executable, "-c", PROBE, str(path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    *reason, finished, dropped = proc.stdout.split()
    assert "write failed" in " ".join(reason) and "File too large" in proc.stdout, proc.stdout
    assert finished == "False" and int(dropped) > 100, proc.stdout
    assert "recording stopped" in proc.stderr, proc.stderr[-2000:]
    n = recover(path, tmp_path / "recovered.mcap")
    assert 0 < n < 200, n  # what was written before the failure


def test_rig_up_does_not_start_below_the_reserve(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = run_rig(out, "--duration", "5", "--set", "run.min_free_mb=100000000")
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "run.min_free_mb" in proc.stderr and "MB free in" in proc.stderr, proc.stderr
    assert not (out / "rig.mcap").exists()


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 25 MB tmpfs: a disk that a 30 Hz image recording fills in seconds."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root (CI runs the tests as root)")
    mnt = tmp_path / "small"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=25m", "tmpfs", str(mnt)], check=True)
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
        shutil.rmtree(mnt, ignore_errors=True)


class RecorderStopWatch:
    """The controller's phases (monotonic time of arrival) and the recorder's recorder.stopped events of a
    running rig, from a Zenoh session on it."""

    def __init__(self, rig: RigProcess) -> None:
        self.statuses: list[tuple[float, str]] = []
        self.stopped: list[tuple[float, m.Event]] = []
        self._lock = threading.Lock()
        self._subs = [rig.session().declare_subscriber(zenoh_key(CONTROLLER_STATUS), self._on_status),
                      rig.session().declare_subscriber(zenoh_key(EVENTS), self._on_event)]

    def _on_status(self, sample: object) -> None:
        st = codec.decode(m.ControllerStatus, sample.payload.to_bytes())  # type: ignore[attr-defined]
        with self._lock:
            self.statuses.append((time.monotonic(), st.phase))

    def _on_event(self, sample: object) -> None:
        ev = codec.decode(m.Event, sample.payload.to_bytes())  # type: ignore[attr-defined]
        if ev.code == "recorder.stopped":
            with self._lock:
                self.stopped.append((time.monotonic(), ev))

    def fly_past_the_stop(self, rig: RigProcess, timeout: float, then: float) -> tuple[float, m.Event]:
        """Wait for the recorder's stop (at most `timeout` s), then `then` s more: the rig goes on, unrecorded."""
        deadline = time.monotonic() + timeout
        while not self.stopped and time.monotonic() < deadline and rig.proc.poll() is None:
            time.sleep(0.1)  # (polling what a callback appends)
        assert self.stopped, "the recorder never stopped"
        t_stop, ev = self.stopped[0]
        while time.monotonic() < t_stop + then and rig.proc.poll() is None:
            time.sleep(0.1)
        for sub in self._subs:
            sub.undeclare()
        return t_stop, ev

    def phases_after(self, t: float) -> list[str]:
        with self._lock:
            return [p for ts, p in self.statuses if ts > t]


def test_a_disk_that_fills_under_a_real_time_hover_stops_the_recording_and_the_vehicle_flies_on(
        small_disk: Path) -> None:
    out = small_disk / "run"
    rig = RigProcess(out, "--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "40",
                     "--set", "run.min_free_mb=5")
    try:
        rig.wait_ready()
        watch = RecorderStopWatch(rig)
        t_stop, _ev = watch.fly_past_the_stop(rig, 120.0, 5.0)  # the images fill 20 MB in about 10 s here
    finally:
        log = rig.close()
    assert rig.proc.returncode == EXIT_RECORDING_STOPPED, log[-3000:]
    after = watch.phases_after(t_stop)
    assert len(after) > 30 and set(after) == {"hover"}, (len(after), set(after))  # 15 Hz for 5 s
    s = summary(out)
    assert s["recording"]["complete"] is False and "disk full" in s["recording"]["reason"], s["recording"]
    assert s["run"]["ok"] is False and s["run"]["errors"] == [], s["run"]
    assert [p for p in s["run"]["problems"] if p.startswith("recording stopped")], s["run"]["problems"]
    assert "died" not in log and "Traceback" not in log, log[-3000:]
    # Both files finished and readable; the rosbag2 index written; the reserve left free.
    meta = _metadata(out / "rig.mcap")
    assert STOPPED_METADATA in meta and "disk full" in meta[STOPPED_METADATA]["reason"], meta
    assert [e.code for e in messages(out / "rig.mcap", EVENTS) if e.source == "recorder"][-1] == "recorder.stopped"
    assert (out / "metadata.yaml").stat().st_size > 0
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(out / "ground.rrd")],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr[-2000:]
    st = os.statvfs(small_disk)
    assert st.f_bavail * st.f_frsize > 2 * 2**20, "the reserve was used up"
    logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
    assert "ground.rrd_stopped" in logs and "recorder.stopped" in logs, logs[-3000:]


@pytest.mark.parametrize("mode", [[], ["--in-process"]], ids=["processes", "in-process"])
def test_a_lockstep_landing_on_a_disk_that_fills_lands_and_says_where_the_recording_stopped(
        small_disk: Path, mode: list[str]) -> None:
    """In-process the summary is computed from the run's own messages: the recording's end still counts."""
    out = small_disk / "run"
    proc = run_rig(out, *mode, "--set", "run.min_free_mb=8")
    assert proc.returncode == EXIT_RECORDING_STOPPED, proc.stdout[-2000:] + proc.stderr[-3000:]
    s = summary(out)
    assert s["run"]["stop_reason"] == "touchdown", s["run"]  # the landing went on to its end
    rec = s["recording"]
    # Stopped in sim time, within the run (not a wall-clock stamp of the ground station's)
    assert rec["complete"] is False and 0.0 < rec["stopped_s"] < 14.0, rec
    odom = list(messages(out / "rig.mcap", VEHICLE_ODOM))
    last = odom[-1].header.stamp.sec + odom[-1].header.stamp.nanosec / 1e9
    assert abs(last - rec["stopped_s"]) < 1.0, (last, rec)  # the recording's last odometry


def test_a_write_refused_under_a_real_time_hover_is_in_the_summary_and_the_exit_status(tmp_path: Path) -> None:
    """The disk refuses the recorder's writes before run.min_free_mb is reached (another process filled it;
    here RLIMIT_FSIZE, set by prlimit as the recorder's command prefix: writes past 400 kB fail with EFBIG).
    rig.mcap is left without its summary section, so the file cannot say that it stopped: the supervisor
    has the recorder's event. The vehicle flies on; the summary and the exit status say the recording is
    incomplete (before, `"complete": null` and exit 0)."""
    from rig.record.mcap_tools import recover

    out = tmp_path / "run"
    rig = RigProcess(out, "--clock", "realtime", "--set", "flow.mode=oracle", "--set", "scenario.land_at=-1",
                     "--duration", "40", "--set", 'services.recorder.command=["prlimit", "--fsize=400000", "--"]')
    try:
        rig.wait_ready()
        watch = RecorderStopWatch(rig)
        t_stop, ev = watch.fly_past_the_stop(rig, 60.0, 3.0)  # 400 kB of oracle traffic: seconds
    finally:
        log = rig.close()
    assert rig.proc.returncode == EXIT_RECORDING_STOPPED, log[-3000:]
    data = {kv.key: kv.value for kv in ev.data}
    assert data["file_finished"] == "False" and "File too large" in data["reason"], data
    after = watch.phases_after(t_stop)
    assert len(after) > 15 and set(after) == {"hover"}, (len(after), set(after))  # 15 Hz for 3 s
    s = summary(out)
    rec = s["recording"]
    assert rec["complete"] is False and rec["file_finished"] is False and "File too large" in rec["reason"], rec
    assert 0.0 < rec["stopped_s"] < 40.0, rec
    assert s["run"]["ok"] is False and s["run"]["errors"] == [], s["run"]
    assert [p for p in s["run"]["problems"] if p.startswith("recording stopped")], s["run"]["problems"]
    assert "died" not in log and "Traceback" not in log, log[-3000:]
    # What was written before the refusal: its complete chunks.
    assert recover(out / "rig.mcap", tmp_path / "fixed.mcap") > 0
