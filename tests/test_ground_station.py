"""The ground station: ground.rrd of a headless run, operator commands in a real-time hover."""

from __future__ import annotations

import re
import subprocess
import threading
import time
import urllib.request
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_ns, to_time
from rig.record.analysis import height_series, messages, stamp_s
from rig.runtime.ros2_graph import zenoh_key
from rig.tools.view import rerun_executable
from services.ground_station.scene import FLOW, IMAGE, TRACKS, H, Scalar, Scene
from tests.conftest import ROOT, RigProcess, free_port, rig_cmd, rig_env, run_rig


def rerun(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([rerun_executable(), *args], capture_output=True, text=True, timeout=60)


def stats_sections(text: str) -> dict[str, dict[str, int]]:
    """`rerun rrd stats` output: the "Num chunks per ..." sections as {name: {key: count}}."""
    out: dict[str, dict[str, int]] = {}
    current = None
    for line in text.splitlines():
        head = re.match(r"Num chunks per (\w+)$", line)
        if head:
            current = out.setdefault(head.group(1), {})
            continue
        row = re.match(r"(\S.*): (\d+)$", line)
        if current is not None and row:
            current[row.group(1)] = int(row.group(2))
        elif current is not None and line and not line.startswith("-"):
            current = None
    return out


def rows_per_entity(rrd: Path) -> Counter[str]:
    """Rows logged per entity (temporal and static), from `rerun rrd print`."""
    proc = rerun("rrd", "print", str(rrd))
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows: Counter[str] = Counter()
    for n, entity in re.findall(r"^Chunk\(\S+\) with (\d+) rows \([^)]*\) - (\S+)", proc.stdout, re.M):
        rows[entity] += int(n)
    return rows


# ---------------------------------------------------------------- headless lockstep run, vision in the loop
def test_headless_run_writes_a_ground_rrd_with_image_overlay_scene_and_series(tmp_path: Path) -> None:
    out = tmp_path / "run"
    duration = 2.0
    proc = run_rig(out, "--duration", str(duration), "--set", "flow.mode=vision")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rrd = out / "ground.rrd"
    verify = rerun("rrd", "verify", str(rrd))
    assert verify.returncode == 0 and "verified without error" in verify.stdout + verify.stderr, verify.stderr
    stats = rerun("rrd", "stats", str(rrd))
    assert stats.returncode == 0, stats.stderr[-2000:]
    sections = stats_sections(stats.stdout)
    entities, components, indexes = sections["entity"], sections["component"], sections["index"]
    for entity in ("/world", "/world/deck", "/world/vehicle", "/world/vehicle/camera", "/" + IMAGE, "/" + TRACKS,
                   "/" + FLOW, "/plots/h/truth", "/plots/w_z/measured", "/plots/w_z/setpoint", "/plots/w_xy/x",
                   "/plots/w_xy/y", "/plots/u/z", "/plots/deck_z/z", "/plots/position/z_estimate",
                   "/plots/position/z_truth", "/log/phase", "/log/events"):
        assert entity in entities, f"{entity} missing from rrd stats: {sorted(entities)}"
    for component in ("Image:buffer", "Points2D:positions", "Arrows2D:vectors", "Pinhole:image_from_camera",
                      "Boxes3D:half_sizes", "Transform3D:translation", "Transform3D:quaternion", "Scalars:scalars",
                      "TextLog:text", "ViewBlueprint:space_origin", "TimePanelBlueprint:timeline"):
        assert components.get(component, 0) > 0, f"{component} missing: {sorted(components)}"
    assert {"sim_time", "wall_time", "blueprint"} <= set(indexes)
    rows = rows_per_entity(rrd)
    # Odometry at ground.pose_rate_hz (30), images at ground.image_rate_hz (10), tracks on every logged image
    # but the first (no frame pair yet), status at 15 Hz; nothing was lost at shutdown.
    assert rows["/" + H + "/truth"] >= 0.9 * 30 * duration
    assert rows["/plots/w_z/measured"] >= 0.9 * 15 * duration
    assert 0.9 * 10 * duration <= rows["/" + IMAGE] <= 10 * duration + 2
    assert rows["/" + TRACKS] >= rows["/" + IMAGE] - 2 and rows["/" + FLOW] == rows["/" + TRACKS]


# ---------------------------------------------------------------- the mapping itself
def _odom(t_ns: int, pos: tuple[float, float, float], vel: tuple[float, float, float]) -> m.Odometry:
    msg = m.Odometry(header=m.Header(stamp=to_time(t_ns)))
    msg.pose.pose.position = m.Point(x=pos[0], y=pos[1], z=pos[2])
    msg.pose.pose.orientation = m.Quaternion(w=1.0)
    msg.twist.twist.linear = m.Vector3(x=vel[0], y=vel[1], z=vel[2])
    return msg


def _scalar(point: object) -> float:
    assert isinstance(point, Scalar), point
    return float(point.value)


def test_height_is_deck_minus_vehicle_with_the_deck_extrapolated_to_the_vehicle_stamp() -> None:
    from rig.config import load

    scene = Scene(load(None, ["flow.mode=oracle"]))
    assert not [p for p, _ in scene.vehicle_odom(_odom(0, (0, 0, -2), (0, 0, 0))) if p == H + "/truth"]
    scene.deck_odom(_odom(0, (0.0, 0.0, 0.1), (0.0, 0.0, 0.5)))
    items = dict(scene.vehicle_odom(_odom(100_000_000, (0.3, 0.0, -1.5), (0.0, 0.0, 0.0))))
    assert abs(_scalar(items[H + "/truth"]) - (0.1 + 0.5 * 0.1 + 1.5)) < 1e-9  # z_G(t) - z
    assert abs(_scalar(items["plots/position/x_truth"]) - 0.3) < 1e-9


def test_tracks_draw_points_and_arrows_that_end_on_them_and_images_honour_the_row_step() -> None:
    from rig.config import load

    scene = Scene(load(None, ["flow.mode=oracle"]))
    tracks = m.FlowTracks(x=[10.0, 20.0], y=[5.0, 6.0], dx=[1.0, -2.0], dy=[0.5, 0.0], inlier=bytes([1, 0]))
    items = dict(scene.tracks(tracks))
    arrows = items[FLOW]
    origins = np.asarray(arrows.origins.as_arrow_array().to_pylist())
    vectors = np.asarray(arrows.vectors.as_arrow_array().to_pylist())
    np.testing.assert_allclose(origins + vectors, [[10.0, 5.0], [20.0, 6.0]])
    colors = items[TRACKS].colors.as_arrow_array().to_pylist()
    assert colors[0] != colors[1]  # inlier and outlier differ
    width, height, step = 5, 3, 8
    data = bytes(range(step * height))
    image = dict(scene.image(m.Image(height=height, width=width, encoding="mono8", step=step, data=data)))[IMAGE]
    buf = np.frombuffer(bytes(image.buffer.as_arrow_array().to_pylist()[0]), np.uint8)
    np.testing.assert_array_equal(buf.reshape(height, width), np.arange(step * height).reshape(height, step)[:, :width])


# ---------------------------------------------------------------- operator commands in a real-time hover
class StatusWatch:
    """The controller status stream of a running rig, seen from the test's own Zenoh session."""

    def __init__(self, session: zenoh.Session) -> None:
        self.cv = threading.Condition()
        self.phases: list[str] = []
        self.last = time.monotonic()  # arrival of the last status
        self.sub = session.declare_subscriber(zenoh_key("rig/controller/status"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        st = codec.decode(m.ControllerStatus, sample.payload.to_bytes())
        with self.cv:
            self.phases.append(st.phase)
            self.last = time.monotonic()
            self.cv.notify_all()

    def wait(self, pred: Callable[[list[str]], bool], timeout: float = 15.0) -> None:
        with self.cv:
            ok = self.cv.wait_for(lambda: pred(self.phases), timeout)
            ago = time.monotonic() - self.last
            assert ok, f"phases seen: {self.phases[-30:]} ({len(self.phases)} in all, the last {ago:.1f} s ago)"

    def wait_phase(self, phase: str, after: int = 0, timeout: float = 15.0) -> int:
        """Index of the first status in `phase` at or after index `after`."""
        self.wait(lambda ps: phase in ps[after:], timeout)
        with self.cv:
            return self.phases.index(phase, after)


def rig_command(endpoint: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(rig_cmd("cmd", *args, "--set", f'zenoh.endpoint="{endpoint}"', "--timeout", "5"),
                          capture_output=True, text=True, timeout=30, env=rig_env(), cwd=ROOT)


def test_operator_commands_in_a_real_time_hover(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    web_port = free_port()
    rig = RigProcess(out, "--clock", "realtime", "--set", "scenario.land_at=-1", "--set", "flow.mode=oracle",
                     "--duration", "60", "--set", 'ground.viewer="serve"', "--set", f"ground.grpc_port={free_port()}",
                     "--set", f"ground.web_port={web_port}")
    try:
        rig.wait_alive(["controller", "ground-station", "recorder"])
        watch = StatusWatch(rig.session())
        watch.wait_phase("hover")
        # Refused: wrong phase, unknown key, out of range, a bad link setting; each with its reason.
        for args, who, reason in ((("resume",), "controller", "phase is hover"),
                                  (("set", "gain=2"), "controller", "unknown key"),
                                  (("set", "k=-1"), "controller", "must be positive"),
                                  (("link", "rig/flow", "latency_ms=-5"), "supervisor", "latency_ms must be"),
                                  (("link", "rig/nope", "latency_ms=5"), "supervisor", "unknown topic")):
            res = rig_command(rig.endpoint, *args)
            assert res.returncode == 1 and f"refused by {who}" in res.stdout and reason in res.stdout, res
        res = rig_command(rig.endpoint, "link", "rig/flow", "latency_ms=5")
        assert res.returncode == 0 and "accepted by supervisor" in res.stdout, res
        res = rig_command(rig.endpoint, "land")
        assert res.returncode == 0 and "accepted by controller" in res.stdout and "hover -> landing" in res.stdout
        landing = watch.wait_phase("landing")
        watch.wait(lambda ps: len(ps) >= landing + 10)  # 10 control steps of descent
        res = rig_command(rig.endpoint, "abort")
        assert res.returncode == 0 and "landing -> abort" in res.stdout, res
        abort = watch.wait_phase("abort", landing)
        watch.wait_phase("hover", abort)  # after controller.abort.duration it holds in hover
        page = urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5).read().decode()
        assert "Rerun" in page  # the web viewer of ground.viewer = "serve"
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    rec = out / "rig.mcap"
    events = messages(rec, "rig/events")
    codes = [e.code for e in events]
    assert "link.changed" in codes
    for code in ("phase.landing", "phase.abort"):
        assert code in codes, codes
    t_land = next(stamp_s(e) for e in events if e.code == "phase.landing")
    t_abort = next(stamp_s(e) for e in events if e.code == "phase.abort")
    t_back = next(stamp_s(e) for e in events if e.code == "phase.hover" and stamp_s(e) > t_abort)
    assert abs((t_back - t_abort) - 2.0) < 0.2  # controller.abort.duration
    h = height_series(messages(rec, "rig/vehicle/odom"), messages(rec, "rig/deck/odom"))
    h_at = lambda t: float(np.interp(t, h.t, h.values[:, 0]))  # noqa: E731
    assert h_at(t_abort) < h_at(t_land) - 0.02  # the landing descended
    assert h_at(t_back) > 1.5 * h_at(t_abort)  # the abort climbed away (eq 25 at -omega)
    phases = [s.phase for s in messages(rec, "rig/controller/status")]
    assert {"hover", "landing", "abort"} <= set(phases)
    # The ground station's recording has the same story, as text logs.
    rrd = out / "ground.rrd"
    assert rerun("rrd", "verify", str(rrd)).returncode == 0
    text = rerun("rrd", "print", "-vvv", str(rrd)).stdout
    for needle in ("phase landing", "phase abort", "hover -> landing (operator land)", "landing -> abort",
                   "refused by controller: resume refused", "link.changed"):
        assert needle in text, needle


def test_a_backlog_logged_in_columns_is_the_recording_of_one_call_per_message(tmp_path: Path) -> None:
    """Live.log_many (the backlog, each series one rr.send_columns) against Live.handlers (one rr.log
    per item): `rerun rrd compare` finds the same data once the wall-clock timelines are left out
    (wall_time: when each was logged here; log_time: Rerun's own, which send_columns does not add)."""
    import json
    import logging
    import time as _time

    from services.ground_station.live import open_live
    from services.ground_station.timelines import KEYS

    run = tmp_path / "src"
    proc = run_rig(run, "--set", "flow.mode=oracle", "--duration", "3", "--without", "ground-station")
    assert proc.returncode == 0, proc.stderr[-3000:]
    arrived = sorted(((to_ns(x.header.stamp), i, key, x) for i, key in enumerate(KEYS)
                      for x in messages(run / "rig.mcap", key)), key=lambda e: e[:2])
    assert {key for _, _, key, _ in arrived} >= {"rig/vehicle/odom", "rig/deck/odom", "rig/controller/status"}

    class GroundNode:  # what open_live reads of the node
        def __init__(self, out: Path) -> None:
            self.cfg = json.loads((run / "config.resolved.json").read_text())
            self.cfg["run"]["out"] = str(out)
            self.log = logging.getLogger("test")
            self.rejected: list[tuple[str, ...]] = []

        def reject(self, *args: str) -> None:
            self.rejected.append(args)

    rrds = []
    for mode in ("one", "many"):
        node = GroundNode(tmp_path / mode / "run")  # one recording name for both
        live = open_live(node, {})  # type: ignore[arg-type]
        if mode == "one":
            for _, _, key, msg in arrived:
                live.handlers[key](msg)
        else:
            live.log_many([(key, msg, _time.time_ns()) for _, _, key, msg in arrived])
        live.rec.flush(timeout_sec=10.0)
        live.rec.disconnect()
        assert not node.rejected
        rrd = tmp_path / f"{mode}.rrd"
        res = rerun("rrd", "filter", "--drop-timeline", "wall_time", "--drop-timeline", "log_time",
                    str(tmp_path / mode / "run" / "ground.rrd"), "-o", str(rrd))
        assert res.returncode == 0, res.stderr[-2000:]
        rrds.append(rrd)
    assert rows_per_entity(rrds[0])["/" + H + "/truth"] > 50
    res = rerun("rrd", "compare", "--unordered", str(rrds[0]), str(rrds[1]))
    assert res.returncode == 0, (res.stdout + res.stderr)[-3000:]
