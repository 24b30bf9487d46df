"""Message -> Rerun entity mapping of the ground station (pure: no I/O, no Zenoh, no time handling).

Entity paths mirror the scene, in world NED (the frames of protocol/frames.py):

    world                          view coordinates: right-handed, z down (NED)
    world/deck                     deck pose (rig/deck/odom) and its plate
    world/vehicle                  vehicle pose (rig/vehicle/odom) and body axes
    world/vehicle/camera           camera mounting (static) and pinhole (rig/camera/info): the frustum
    world/vehicle/camera/image     rig/camera/image (mono8)
        .../image/tracks           tracked points (rig/flow/tracks), green inliers, red outliers
        .../image/flow             their displacement since the older frame, as arrows
    plots/...                      time series (h, w against omega*, u, deck height, eq 34 estimate)
    log/events, log/phase, log/commands   text logs

Each method takes a decoded message and returns the (entity path, archetype) pairs to log at its stamp;
a point of a time series is a Scalar (live.py logs it as rr.Scalars, or a run of them as one column).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import rerun as rr

from protocol.stamps import to_ns

WORLD = "world"
DECK = "world/deck"
VEHICLE = "world/vehicle"
CAMERA = "world/vehicle/camera"
IMAGE = "world/vehicle/camera/image"
TRACKS = IMAGE + "/tracks"
FLOW = IMAGE + "/flow"

H = "plots/h"
W_Z = "plots/w_z"
W_XY = "plots/w_xy"
U = "plots/u"
DECK_Z = "plots/deck_z"
POSITION = "plots/position"
EVENTS = "log/events"
PHASE = "log/phase"
COMMANDS = "log/commands"

# Columns: the camera axes (x right, y down, z optical axis) in body FRD: x_c = body y, y_c = -body x,
# z_c = body z (the default mounting of the renderer and the estimator).
R_BODY_CAMERA = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
DECK_HALF_SIZE = 1.0  # (m) drawn plate; the simulated deck plane is unbounded
IMAGE_PLANE_M = 0.4  # frustum depth drawn in the 3D view

# Series: path -> (legend name, colour).
SERIES: dict[str, tuple[str, tuple[int, int, int]]] = {
    f"{H}/truth": ("h = z_G - z (truth)", (31, 119, 180)),
    f"{W_Z}/measured": ("w_z measured", (31, 119, 180)),
    f"{W_Z}/setpoint": ("omega* (set-point)", (214, 39, 40)),
    f"{W_XY}/x": ("w_x", (31, 119, 180)),
    f"{W_XY}/y": ("w_y", (255, 127, 14)),
    f"{U}/x": ("u_x", (31, 119, 180)),
    f"{U}/y": ("u_y", (255, 127, 14)),
    f"{U}/z": ("u_z", (44, 160, 44)),
    f"{DECK_Z}/z": ("z_G (NED)", (148, 103, 189)),
    **{f"{POSITION}/{axis}_estimate": (f"{axis} estimate eq 34", c)
       for axis, c in (("x", (31, 119, 180)), ("y", (255, 127, 14)), ("z", (44, 160, 44)))},
    **{f"{POSITION}/{axis}_truth": (f"{axis} truth", c)
       for axis, c in (("x", (140, 180, 220)), ("y", (255, 190, 130)), ("z", (150, 220, 150)))},
}

LEVELS = {10: "DEBUG", 20: "INFO", 30: "WARN", 40: "ERROR"}

Logged = list[tuple[str, Any]]


class Scalar(NamedTuple):
    """One point of a plotted series (rr.Scalars): a plain value until it is logged, so that a backlog
    of them goes to Rerun as one column per series."""

    value: float


def level_name(level: int) -> str:
    for threshold in (40, 30, 20):
        if level >= threshold:
            return LEVELS[threshold]
    return "DEBUG"


def _xyz(v: Any) -> list[float]:
    return [v.x, v.y, v.z]


def pinhole_from_fov(width: int, height: int, fov_deg: float) -> rr.Pinhole:
    """Square pixels, centred principal point, horizontal field of view (the renderer's camera)."""
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return rr.Pinhole(image_from_camera=[[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]],
                      resolution=[width, height], camera_xyz=rr.ViewCoordinates.RDF,
                      image_plane_distance=IMAGE_PLANE_M)


@dataclass
class _Pose:
    t_ns: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]

    def at(self, t_ns: int) -> tuple[float, float, float]:
        dt = (t_ns - self.t_ns) / 1e9
        return (self.position[0] + self.velocity[0] * dt, self.position[1] + self.velocity[1] * dt,
                self.position[2] + self.velocity[2] * dt)


def _pose(msg: Any) -> _Pose:
    p, v = msg.pose.pose.position, msg.twist.twist.linear
    return _Pose(to_ns(msg.header.stamp), (p.x, p.y, p.z), (v.x, v.y, v.z))


class Scene:
    """The state the mapping needs across messages (latest deck pose, phase, camera intrinsics)."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        self.cfg = cfg
        self._deck: _Pose | None = None
        self._phase = ""
        self._alarm = ""
        self._intrinsics: tuple[Any, ...] | None = None

    # ---------------------------------------------------------------- static content
    def static(self) -> Logged:
        out: Logged = [
            (WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_DOWN),
            (DECK, rr.Boxes3D(centers=[[0.0, 0.0, 0.01]], half_sizes=[[DECK_HALF_SIZE, DECK_HALF_SIZE, 0.01]],
                              colors=[(120, 120, 120)], fill_mode="solid")),
            (VEHICLE, rr.TransformAxes3D(0.3)),
            (CAMERA, rr.Transform3D(mat3x3=R_BODY_CAMERA)),
        ]
        out += [(path, rr.SeriesLines(names=name, colors=[color])) for path, (name, color) in SERIES.items()]
        return out

    def initial(self) -> Logged:
        """Logged at scenario time 0: the camera from the config until rig/camera/info says otherwise."""
        c = self.cfg["camera"]
        return [(CAMERA, pinhole_from_fov(int(c["width"]), int(c["height"]), float(c["fov_deg"])))]

    # ---------------------------------------------------------------- messages
    def deck_odom(self, msg: Any) -> Logged:
        self._deck = _pose(msg)
        q = msg.pose.pose.orientation
        return [(DECK, rr.Transform3D(translation=list(self._deck.position),
                                      quaternion=rr.Quaternion(xyzw=[q.x, q.y, q.z, q.w]))),
                (f"{DECK_Z}/z", Scalar(self._deck.position[2]))]

    def vehicle_odom(self, msg: Any) -> Logged:
        veh = _pose(msg)
        q = msg.pose.pose.orientation
        out: Logged = [(VEHICLE, rr.Transform3D(translation=list(veh.position),
                                                quaternion=rr.Quaternion(xyzw=[q.x, q.y, q.z, q.w])))]
        if self._deck is not None:
            deck = self._deck.at(veh.t_ns)  # deck extrapolated to the vehicle stamp
            rel = [veh.position[i] - deck[i] for i in range(3)]
            out.append((f"{H}/truth", Scalar(-rel[2])))  # h = z_G - z
            out += [(f"{POSITION}/{axis}_truth", Scalar(rel[i])) for i, axis in enumerate("xyz")]
        return out

    def camera_info(self, msg: Any) -> Logged:
        key = (msg.width, msg.height, *msg.k)
        if key == self._intrinsics:
            return []  # one CameraInfo per image, almost always the same
        self._intrinsics = key
        k = msg.k
        return [(CAMERA, rr.Pinhole(image_from_camera=[[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]],
                                    resolution=[msg.width, msg.height], camera_xyz=rr.ViewCoordinates.RDF,
                                    image_plane_distance=IMAGE_PLANE_M))]

    def image(self, msg: Any) -> Logged:
        channels = {"mono8": 1, "rgb8": 3}.get(msg.encoding)
        if channels is None or msg.height == 0 or msg.width == 0:
            return []
        buf = np.frombuffer(msg.data, dtype=np.uint8)
        step = msg.step or msg.width * channels
        if buf.size < step * msg.height:
            return []
        rows = buf[: step * msg.height].reshape(msg.height, step)[:, : msg.width * channels]
        if channels == 1:
            return [(IMAGE, rr.Image(rows, color_model="L"))]
        return [(IMAGE, rr.Image(rows.reshape(msg.height, msg.width, 3), color_model="RGB"))]

    def tracks(self, msg: Any) -> Logged:
        n = min(len(msg.x), len(msg.y), len(msg.dx), len(msg.dy))
        x, y = np.asarray(msg.x[:n], dtype=np.float32), np.asarray(msg.y[:n], dtype=np.float32)
        d = np.column_stack([np.asarray(msg.dx[:n], dtype=np.float32), np.asarray(msg.dy[:n], dtype=np.float32)])
        inlier = np.frombuffer(bytes(msg.inlier), dtype=np.uint8)[:n]
        if inlier.size < n:
            inlier = np.concatenate([inlier, np.zeros(n - inlier.size, dtype=np.uint8)])
        colors = np.where(inlier[:, None] > 0, np.array([[40, 220, 40]], np.uint8), np.array([[230, 40, 40]], np.uint8))
        pts = np.column_stack([x, y])
        # Arrows end at the tracked point: they show where it came from in the older frame.
        return [(TRACKS, rr.Points2D(pts, colors=colors, radii=1.5)),
                (FLOW, rr.Arrows2D(origins=pts - d, vectors=d, colors=colors))]

    def status(self, msg: Any) -> Logged:
        out: Logged = [
            (f"{W_Z}/measured", Scalar(msg.w_measured.z)),
            (f"{W_Z}/setpoint", Scalar(msg.w_setpoint.z)),
            (f"{W_XY}/x", Scalar(msg.w_measured.x)),
            (f"{W_XY}/y", Scalar(msg.w_measured.y)),
        ]
        out += [(f"{U}/{axis}", Scalar(v)) for axis, v in zip("xyz", _xyz(msg.u), strict=True)]
        out += [(f"{POSITION}/{axis}_estimate", Scalar(v))
                for axis, v in zip("xyz", _xyz(msg.position_estimate), strict=True)]
        if msg.phase != self._phase:
            self._phase = msg.phase
            out.append((PHASE, rr.TextLog(f"phase {msg.phase}", level="INFO")))
        if msg.alarm != self._alarm:
            self._alarm = msg.alarm
            out.append((PHASE, rr.TextLog(f"alarm: {msg.alarm}" if msg.alarm else "alarm cleared",
                                          level="WARN" if msg.alarm else "INFO")))
        return out

    def event(self, msg: Any) -> Logged:
        data = " ".join(f"{kv.key}={kv.value}" for kv in msg.data)
        text = f"[{msg.source}] {msg.code}: {msg.text}" + (f" ({data})" if data else "")
        return [(EVENTS, rr.TextLog(text, level=level_name(msg.level)))]

    def command_result(self, msg: Any) -> Logged:
        verdict = "accepted" if msg.accepted else "refused"
        return [(COMMANDS, rr.TextLog(f"#{msg.id} {verdict} by {msg.source}: {msg.message}",
                                      level="INFO" if msg.accepted else "WARN"))]
