"""The ground station's Rerun side: the recording, the scene, and a handler per subscribed topic that
logs it (decimated by header stamp: images at ground.image_rate_hz, odometry at ground.pose_rate_hz;
decoding costs microseconds, logging is what costs). Timelines: `sim_time` (scenario time from the
header stamps) and `wall_time` (when the ground station received the message)."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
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
from services.ground_station.scene import Logged, Scene
from services.ground_station.timelines import KEYS, SIM_TIME, WALL_TIME

PENDING_TRACKS = 8  # frame pairs kept while waiting for the image they belong to


@dataclass
class Live:
    rec: rr.RecordingStream
    where: str
    handlers: dict[str, Callable[[Any], None]]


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

    def log_at(stamp_ns: int, items: Logged) -> None:
        if not items:
            return
        rec.set_time(SIM_TIME, duration=np.timedelta64(stamp_ns - epoch, "ns"))
        rec.set_time(WALL_TIME, timestamp=np.datetime64(time.time_ns(), "ns"))
        for path, archetype in items:
            rec.log(path, archetype)

    def handler(key: str, mapping: Callable[[Any], Logged]) -> Callable[[Any], None]:
        def on_msg(msg: Any) -> None:
            try:
                log_at(to_ns(msg.header.stamp), mapping(msg))
            except Exception as exc:  # a message it cannot draw must not take the ground station down
                node.reject(key, "display", str(exc))
                return
            counts[key] = counts.get(key, 0) + 1

        return on_msg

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

    handlers = {key: handler(key, mapping) for key, mapping in (
        (DECK_ODOM, every(g["pose_rate_hz"], scene.deck_odom)),
        (VEHICLE_ODOM, every(g["pose_rate_hz"], scene.vehicle_odom)),
        (CAMERA_INFO, scene.camera_info),
        (CAMERA_IMAGE, every(g["image_rate_hz"], on_image)),
        (FLOW_TRACKS, on_tracks),
        (CONTROLLER_STATUS, scene.status),
        (EVENTS, scene.event),
        (COMMAND_RESULT, scene.command_result),
    )}
    assert set(handlers) == set(KEYS)
    return Live(rec, where, handlers)
