"""flow-estimator, vision mode: Lucas-Kanade on rig/camera/image, derotated with rig/vehicle/imu.

Each image (reactive) is paired with the gyro samples of the frame interval and the attitude at
its exposure time (interpolated from the IMU orientation), and the fit of eq 6 is published on
rig/flow stamped with the newer frame's exposure time (stamp_prev = the older frame's).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from protocol import frames
from protocol import messages as m
from protocol.schema_fields import from_config
from protocol.topics import CAMERA_IMAGE, CAMERA_INFO, FLOW, FLOW_TRACKS, VEHICLE_IMU
from services.flow_estimator.estimator import EstimatorConfig, VisionFlowEstimator

IMU_HORIZON_S = 0.5  # IMU history kept behind the newest frame
MAX_EXTRAPOLATION_S = 0.1  # attitude carried forward past the newest IMU sample at most this long


def _slerp(q0: tuple[float, ...], q1: tuple[float, ...], u: float) -> tuple[float, ...]:
    dot = sum(a * b for a, b in zip(q0, q1, strict=True))
    if dot < 0.0:
        q1, dot = tuple(-c for c in q1), -dot
    if dot > 0.9995:
        q = tuple(a + u * (b - a) for a, b in zip(q0, q1, strict=True))
    else:
        th = math.acos(dot)
        s0, s1 = math.sin((1 - u) * th) / math.sin(th), math.sin(u * th) / math.sin(th)
        q = tuple(s0 * a + s1 * b for a, b in zip(q0, q1, strict=True))
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)


def _propagate(q: tuple[float, ...], rate: tuple[float, float, float], dt: float) -> tuple[float, ...]:
    """Attitude q (x, y, z, w, body -> world) carried forward dt s at the constant body rate (eq 3)."""
    wx, wy, wz = rate
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    if n * dt < 1e-12:
        return q
    s, c = math.sin(0.5 * n * dt) / n, math.cos(0.5 * n * dt)
    bx, by, bz, bw = wx * s, wy * s, wz * s, c  # body-frame increment: q(t + dt) = q (x) dq
    x, y, z, w = q
    return (w * bx + x * bw + y * bz - z * by, w * by - x * bz + y * bw + z * bx,
            w * bz + x * by - y * bx + z * bw, w * bw - x * bx - y * by - z * bz)


def attitude_at(imu: Sequence[tuple[float, tuple[float, float, float], tuple[float, float, float, float]]],
                t: float) -> tuple[float, ...] | None:
    """Attitude at time t from the IMU samples (t, body rate, orientation), in time order: slerp
    between the two around t; past the newest (a late IMU message on a busy machine) that one carried
    forward with its body rate, at most MAX_EXTRAPOLATION_S; None without samples."""
    if not imu:
        return None
    before = [s for s in imu if s[0] <= t]
    after = [s for s in imu if s[0] >= t]
    if not before:
        return after[0][2]
    if not after:
        last = before[-1]
        return _propagate(last[2], last[1], min(t - last[0], MAX_EXTRAPOLATION_S))
    a, b = before[-1], after[0]
    if b[0] == a[0]:
        return a[2]
    return _slerp(a[2], b[2], (t - a[0]) / (b[0] - a[0]))


def setup_vision(node: Any) -> None:
    cv2.setNumThreads(1)
    config = from_config(EstimatorConfig, node.cfg)
    pub = node.publisher(FLOW)
    tracks_pub = node.publisher(FLOW_TRACKS)
    imu: deque[tuple[float, tuple[float, float, float], tuple[float, float, float, float]]] = deque(maxlen=2000)
    state: dict[str, Any] = {"est": None, "info": None, "prev": None, "frames": 0, "failed": 0, "dropped": 0}

    def on_imu(msg: m.Imu) -> None:
        g, q = msg.angular_velocity, msg.orientation
        imu.append((node.model_time(msg.header.stamp), (g.x, g.y, g.z), (q.x, q.y, q.z, q.w)))

    def check_info(msg: m.CameraInfo) -> str | None:
        # A new camera: build its estimator here, so that intrinsics it cannot work with (an
        # aperture too small for flow.n_points, a singular K) are refused and the old one is kept.
        key = (msg.width, msg.height, tuple(msg.k))
        if state["est"] is not None and state["info"] == key:
            return None
        try:
            state["next"] = (key, VisionFlowEstimator({"k": list(msg.k), "width": msg.width, "height": msg.height},
                                                      config=config))
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return "out-of-range"
        return None

    def on_info(msg: m.CameraInfo) -> None:
        pending = state.pop("next", None)
        if pending is not None:
            state["info"], state["est"] = pending

    def check_image(msg: m.Image) -> str | None:
        # After the runtime's standard checks (sizes vs step * height, stamps): what this estimator needs.
        if msg.encoding not in ("mono8", "8UC1"):
            return "encoding"
        info = state["info"]
        if info is not None and (msg.width, msg.height) != info[:2]:
            return "mismatch"  # not the camera the estimator was built for
        return None

    def on_image(msg: m.Image) -> None:
        est = state["est"]
        if est is None:
            return
        t = node.model_time(msg.header.stamp)
        img = np.frombuffer(msg.data, np.uint8, count=msg.step * msg.height).reshape(msg.height, msg.step)
        img = img[:, : msg.width]
        t_prev = state["prev"]
        lo = (t_prev if t_prev is not None else t) - 0.02
        gyro = np.array([(s[0], *s[1]) for s in imu if lo <= s[0] <= t]) if imu else None
        dropped = est.dropped
        res = est.process(img, t, gyro, attitude_at(imu, t))
        if est.dropped != dropped:  # within min_dt of the previous frame: not measured, not published
            state["dropped"] += 1
            return
        state["prev"] = t
        # Later frames need samples from t - 0.02 on (and the last one before, for attitude_at): drop
        # the older ones, so that each frame scans a fraction of a second of IMU, not the whole deque.
        cutoff = t - IMU_HORIZON_S
        while len(imu) > 1 and imu[1][0] < cutoff:
            imu.popleft()
        if res is None:
            return
        f = res.message_fields()
        valid = res.valid
        w = f["w"] if valid else (0.0, 0.0, 0.0)
        wb = f["w_body"] if valid else (0.0, 0.0, 0.0)
        state["frames"] += 1
        state["failed"] += int(not valid)
        pub.publish(m.OpticalFlow(
            header=m.Header(stamp=msg.header.stamp, frame_id=frames.WORLD),
            stamp_prev=node.stamp_at(res.stamp_prev),
            w=m.Vector3(x=w[0], y=w[1], z=w[2]), w_body=m.Vector3(x=wb[0], y=wb[1], z=wb[2]),
            n_points=f["n_points"], n_tracked=f["n_tracked"], quality=f["quality"] if valid else 0.0,
            residual=f["residual"] if math.isfinite(f["residual"]) else 0.0, status=f["status"], source="vision"))
        if tracks_pub is not None and res.points is not None:
            pts, flow = np.asarray(res.points_prev, np.float32), np.asarray(res.flow, np.float32)
            ok = np.isfinite(pts).all(axis=1) & np.isfinite(flow).all(axis=1)
            inl = np.asarray(res.inliers, bool) & ok
            tracks_pub.publish(m.FlowTracks(
                header=m.Header(stamp=msg.header.stamp, frame_id=frames.CAMERA),
                x=pts[ok, 0].tolist(), y=pts[ok, 1].tolist(), dx=flow[ok, 0].tolist(), dy=flow[ok, 1].tolist(),
                inlier=bytes(inl[ok].astype(np.uint8))))

    node.subscribe(VEHICLE_IMU, on_imu)
    node.subscribe(CAMERA_INFO, on_info, validate=check_info)
    node.subscribe(CAMERA_IMAGE, on_image, validate=check_image)
    node.on_params(lambda: {"mode": "vision", "frames": state["frames"], "failed": state["failed"],
                            "dropped": state["dropped"]})
