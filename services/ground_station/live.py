"""The ground station's Rerun side: the recording, the scene, and a handler per subscribed topic that
logs it (decimated by header stamp: images at ground.image_rate_hz, odometry at ground.pose_rate_hz;
decoding costs microseconds, logging is what costs). Timelines: `sim_time` (scenario time from the
header stamps) and `wall_time` (when the ground station received the message). What arrived while
Rerun opened (in a short lockstep run: all of it) is logged at once, each series as one column."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from protocol.service_api import ServiceNode
from protocol.stamps import to_ns
from protocol.topics import (
    CAMERA_IMAGE,
    CAMERA_INFO,
    COMMAND_RESULT,
    CONTROLLER_STATUS,
    DECK_ODOM,
    EVENTS,
    FLOW_TRACKS,
    VEHICLE_ODOM,
)
from services.ground_station.recording import open_recording, writes_footer
from services.ground_station.scene import Logged, Scalar, Scene
from services.ground_station.timelines import KEYS, SIM_TIME, WALL_TIME

PENDING_TRACKS = 8  # frame pairs kept while waiting for the image they belong to


@dataclass
class Live:
    rec: rr.RecordingStream
    where: str
    handlers: dict[str, Callable[[Any], None]]  # per subscribed key: log one message now
    log_many: Callable[[Iterable[tuple[str, Any, int]]], None]  # (key, message, arrival wall ns) in order


def open_live(node: ServiceNode, counts: dict[str, int]) -> Live:
    """Open the recording, log the static scene, and return the handler of every subscribed key."""
    cfg = node.cfg
    g = cfg["ground"]
    out = Path(cfg["run"]["out"] or ".")
    rec, where = open_recording(cfg, out / "ground.rrd")
    node.log.info("ground station: %s (recording %s, %s)", where, out / "ground.rrd",
                  "with an RRD footer" if writes_footer(cfg) else "streamed without an RRD footer (long run)")
    scene = Scene(cfg)
    # Scenario time 0: sim time 0 in lockstep, run.epoch_ns in real time. (The node itself runs on
    # the wall clock either way, so node.epoch_ns is not the scenario origin in lockstep.)
    epoch = int(cfg["run"]["epoch_ns"]) if cfg["run"]["clock"] == "realtime" else 0

    for path, archetype in scene.static():
        rec.log(path, archetype, static=True)
    rec.set_time(SIM_TIME, duration=0.0)
    rec.set_time(WALL_TIME, timestamp=np.datetime64(time.time_ns(), "ns"))
    for path, archetype in scene.initial():
        rec.log(path, archetype)

    def log_at(stamp_ns: int, items: Logged, wall_ns: int | None = None) -> None:
        if not items:
            return
        rec.set_time(SIM_TIME, duration=np.timedelta64(stamp_ns - epoch, "ns"))
        rec.set_time(WALL_TIME, timestamp=np.datetime64(time.time_ns() if wall_ns is None else wall_ns, "ns"))
        for path, archetype in items:
            rec.log(path, rr.Scalars(archetype.value) if type(archetype) is Scalar else archetype)

    def handler(key: str, mapping: Callable[[Any], Logged]) -> Callable[[Any], None]:
        def on_msg(msg: Any) -> None:
            try:
                log_at(to_ns(msg.header.stamp), mapping(msg))
            except Exception as exc:  # a message it cannot draw must not take the ground station down
                node.reject(key, "display", str(exc))
                return
            counts[key] = counts.get(key, 0) + 1

        return on_msg

    def log_many(entries: Iterable[tuple[str, Any, int]]) -> None:
        """Messages in arrival order, mapped in that order; the series points go out as one column each
        (rr.send_columns: the same rows as one log call each, at a fraction of the cost)."""
        series: dict[str, tuple[list[int], list[int], list[float]]] = {}
        for key, msg, wall_ns in entries:
            try:
                stamp = to_ns(msg.header.stamp)
                items = mappings[key](msg)
                points = [(path, float(a.value)) for path, a in items if type(a) is Scalar]
                log_at(stamp, [(path, a) for path, a in items if type(a) is not Scalar], wall_ns)
            except Exception as exc:  # as on_msg: nothing of this message is logged
                node.reject(key, "display", str(exc))
                continue
            for path, value in points:
                col = series.get(path)
                if col is None:
                    col = series[path] = ([], [], [])
                col[0].append(stamp - epoch)
                col[1].append(wall_ns)
                col[2].append(value)
            counts[key] = counts.get(key, 0) + 1
        for path, (sim, wall, values) in series.items():
            rec.send_columns(path, indexes=[rr.TimeColumn(SIM_TIME, duration=np.array(sim, dtype="timedelta64[ns]")),
                                            rr.TimeColumn(WALL_TIME, timestamp=np.array(wall, dtype="datetime64[ns]"))],
                             columns=rr.Scalars.columns(scalars=np.array(values, dtype=np.float64)))

    # Tracks are drawn on the image of the same stamp: images are decimated, tracks wait for theirs.
    image_stamps: deque[int] = deque(maxlen=PENDING_TRACKS)
    pending: dict[int, Any] = {}

    def on_image(msg: Any) -> Logged:
        stamp = to_ns(msg.header.stamp)
        image_stamps.append(stamp)
        items = scene.image(msg)
        waiting = pending.pop(stamp, None)
        if waiting is not None:
            items += scene.tracks(waiting)
        return items

    def on_tracks(msg: Any) -> Logged:
        stamp = to_ns(msg.header.stamp)
        if stamp in image_stamps:
            return scene.tracks(msg)
        pending[stamp] = msg
        while len(pending) > PENDING_TRACKS:
            del pending[min(pending)]
        return []

    def every(rate_hz: float, mapping: Callable[[Any], Logged]) -> Callable[[Any], Logged]:
        """Keep a message when a full period of sim time has passed since the last kept one."""
        period = 1e9 / float(rate_hz) * 0.995  # slack: a 30 Hz stream at 10 Hz keeps every third
        last: list[int | None] = [None]

        def keep(msg: Any) -> Logged:
            stamp = to_ns(msg.header.stamp)
            if last[0] is not None and 0 <= stamp - last[0] < period:
                return []
            last[0] = stamp
            return mapping(msg)

        return keep

    mappings: dict[str, Callable[[Any], Logged]] = {
        DECK_ODOM: every(g["pose_rate_hz"], scene.deck_odom),
        VEHICLE_ODOM: every(g["pose_rate_hz"], scene.vehicle_odom),
        CAMERA_INFO: scene.camera_info,
        CAMERA_IMAGE: every(g["image_rate_hz"], on_image),
        FLOW_TRACKS: on_tracks,
        CONTROLLER_STATUS: scene.status,
        EVENTS: scene.event,
        COMMAND_RESULT: scene.command_result,
    }
    assert set(mappings) == set(KEYS)
    return Live(rec, where, {key: handler(key, mapping) for key, mapping in mappings.items()}, log_many)
