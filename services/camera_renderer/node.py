"""camera-renderer node: renders rig/camera/image (mono8) and rig/camera/info at camera.rate_hz
from the ground-truth camera pose at the exposure time, over the textured deck."""

from __future__ import annotations

import math
from typing import Any

import cv2

from protocol import frames
from protocol import messages as m
from protocol.schema_fields import from_config
from protocol.service_api import ServiceNode
from protocol.stamps import to_ns
from protocol.topics import CAMERA_IMAGE, CAMERA_INFO, DECK_ODOM, VEHICLE_ODOM
from services.camera_renderer.config import CameraConfig


def extrapolate_pose(odom: Any, dt: float, accel: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Pose at stamp + dt: position with the velocity and the acceleration `accel` (m/s^2), attitude
    with the body rate (first order)."""
    p, v = odom.pose.pose.position, odom.twist.twist.linear
    q, w = odom.pose.pose.orientation, odom.twist.twist.angular
    h = 0.5 * dt * dt
    pos = (p.x + v.x * dt + accel[0] * h, p.y + v.y * dt + accel[1] * h, p.z + v.z * dt + accel[2] * h)
    if dt == 0.0:
        return pos, (q.x, q.y, q.z, q.w)
    # q' = 0.5 q (x) (0, w) in body frame
    hx, hy, hz = 0.5 * w.x * dt, 0.5 * w.y * dt, 0.5 * w.z * dt
    qx = q.x + (q.w * hx + q.y * hz - q.z * hy)
    qy = q.y + (q.w * hy + q.z * hx - q.x * hz)
    qz = q.z + (q.w * hz + q.x * hy - q.y * hx)
    qw = q.w - (q.x * hx + q.y * hy + q.z * hz)
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    return pos, (qx / n, qy / n, qz / n, qw / n)


def odom_acceleration(prev: Any, odom: Any, max_gap: float = 0.1) -> tuple[float, float, float]:
    """(m/s^2) acceleration between two odometry messages (finite difference of their velocities);
    0 when they are not in order or further apart than max_gap (s)."""
    dt = (to_ns(odom.header.stamp) - to_ns(prev.header.stamp)) / 1e9
    if not 0.0 < dt <= max_gap:
        return (0.0, 0.0, 0.0)
    v0, v1 = prev.twist.twist.linear, odom.twist.twist.linear
    return ((v1.x - v0.x) / dt, (v1.y - v0.y) / dt, (v1.z - v0.z) / dt)


def setup(node: ServiceNode) -> None:
    cv2.setNumThreads(1)
    camera = from_config(CameraConfig, node.cfg)
    renderer = camera.renderer()
    info = renderer.camera_info()
    image_pub = node.publisher(CAMERA_IMAGE)
    info_pub = node.publisher(CAMERA_INFO)
    latest: dict[str, Any] = {"vehicle": None, "deck": None, "accel": (0.0, 0.0, 0.0)}
    rate = camera.rate_hz
    stats = {"frames": 0, "skipped": 0, "late": 0}
    last = {"t": -math.inf}

    def on_vehicle(msg: m.Odometry) -> None:
        if latest["vehicle"] is not None:
            latest["accel"] = odom_acceleration(latest["vehicle"], msg)
        latest["vehicle"] = msg

    def on_deck(msg: m.Odometry) -> None:
        latest["deck"] = msg

    def render() -> None:
        veh, deck = latest["vehicle"], latest["deck"]
        if veh is None or deck is None:
            stats["skipped"] += 1
            return
        t = node.elapsed()
        if t - last["t"] < 0.5 / rate:
            # Real time, a timer catching up after a stall: its frames would carry the same or almost
            # the same exposure time (the node's clock does not step back to a late tick's due time).
            # A camera does not expose twice within half its frame interval: skip it.
            stats["late"] += 1
            return
        # Second order: when the plant is late (a busy machine), the pose it will integrate for now
        # with the thrust it holds is the constant-acceleration one, not the constant-velocity one.
        pos, q = extrapolate_pose(veh, t - node.model_time(veh.header.stamp), latest["accel"])
        dp, dv = deck.pose.pose.position, deck.twist.twist.linear
        ddt = t - node.model_time(deck.header.stamp)
        deck_pos = (dp.x + dv.x * ddt, dp.y + dv.y * ddt, dp.z + dv.z * ddt)
        if deck_pos[2] - pos[2] <= 1e-3:
            stats["skipped"] += 1  # camera at or below the deck surface: nothing to see
            return
        img = renderer.render(pos, q, deck_pos, frame_index=round(t * rate))
        header = m.Header(stamp=node.stamp(), frame_id=frames.CAMERA)
        info_pub.publish(m.CameraInfo(
            header=header, height=info["height"], width=info["width"],
            distortion_model=info["distortion_model"], d=list(info["d"]), k=tuple(info["k"]),
            r=tuple(info["r"]), p=tuple(info["p"])))
        image_pub.publish(m.Image(header=header, height=img.shape[0], width=img.shape[1], encoding="mono8",
                                  is_bigendian=0, step=img.shape[1], data=img.tobytes()))
        stats["frames"] += 1
        last["t"] = t

    node.subscribe(VEHICLE_ODOM, on_vehicle)
    node.subscribe(DECK_ODOM, on_deck)
    node.timer("render", render)
    node.on_params(lambda: {**stats, "width": info["width"], "height": info["height"]})
