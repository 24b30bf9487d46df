"""Pinhole camera model shared by the flow estimator and the camera renderer.

Frames (protocol.frames): body FRD; camera optical frame CAMERA with x right and y down in the image
and z along the optical axis. The default mounting puts the camera at the centre of mass looking
down the body z axis with image "up" towards body forward:

    x_c = body y (right),  y_c = -body x,  z_c = body z.

``r_body_camera`` is the rotation taking camera-frame vectors into the body frame (its columns are
the camera axes written in body coordinates). Pixel centres are at integer coordinates (OpenCV), so
a symmetric camera has cx = (width - 1) / 2, cy = (height - 1) / 2. No lens distortion (D = 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.frames import CAMERA

__all__ = ["R_BODY_CAMERA_DEFAULT", "CameraModel"]

# Columns: x_c, y_c, z_c expressed in body FRD.
R_BODY_CAMERA_DEFAULT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
R_BODY_CAMERA_DEFAULT.setflags(write=False)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Pinhole intrinsics (pixels) plus the camera-to-body mounting rotation."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    r_body_camera: np.ndarray = field(default_factory=lambda: R_BODY_CAMERA_DEFAULT.copy())

    def __post_init__(self) -> None:
        r = np.asarray(self.r_body_camera, dtype=float).reshape(3, 3)
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0.0:
            raise ValueError("r_body_camera must be a rotation matrix")
        r = r.copy()
        r.setflags(write=False)
        object.__setattr__(self, "r_body_camera", r)

    @classmethod
    def from_fov(
        cls, width: int = 320, height: int = 240, fov_deg: float = 30.0, mounting: np.ndarray | None = None
    ) -> CameraModel:
        """Square-pixel camera with horizontal field of view ``fov_deg``, principal point centred."""
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
        return cls(
            f,
            f,
            (width - 1) / 2.0,
            (height - 1) / 2.0,
            int(width),
            int(height),
            R_BODY_CAMERA_DEFAULT.copy() if mounting is None else np.asarray(mounting, float),
        )

    @classmethod
    def from_camera_info(cls, info: Mapping[str, Any], mounting: np.ndarray | None = None) -> CameraModel:
        """From a CameraInfo-like mapping: ``k`` (or ``K``) row-major 3x3, ``width``, ``height``."""
        k = np.asarray(info["k"] if "k" in info else info["K"], dtype=float).reshape(3, 3)
        return cls(
            float(k[0, 0]),
            float(k[1, 1]),
            float(k[0, 2]),
            float(k[1, 2]),
            int(info["width"]),
            int(info["height"]),
            R_BODY_CAMERA_DEFAULT.copy() if mounting is None else np.asarray(mounting, float),
        )

    @classmethod
    def coerce(cls, intrinsics: Any, mounting: np.ndarray | None = None) -> CameraModel:
        """Accept a CameraModel, a CameraInfo-like mapping, or an object with fx, fy, cx, cy, width,
        height attributes (e.g. the renderer's intrinsics)."""
        if isinstance(intrinsics, CameraModel):
            if mounting is None:
                return intrinsics
            i = intrinsics
            return cls(i.fx, i.fy, i.cx, i.cy, i.width, i.height, mounting)
        if isinstance(intrinsics, Mapping):
            return cls.from_camera_info(intrinsics, mounting)
        vals = [getattr(intrinsics, a) for a in ("fx", "fy", "cx", "cy", "width", "height")]
        if mounting is None:
            mounting = getattr(intrinsics, "r_body_camera", None)
        return cls(
            float(vals[0]), float(vals[1]), float(vals[2]), float(vals[3]),
            int(vals[4]),
            int(vals[5]),
            R_BODY_CAMERA_DEFAULT.copy() if mounting is None else np.asarray(mounting, float),
        )

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def camera_info(self, frame_id: str = CAMERA) -> dict[str, Any]:
        """CameraInfo-like dict with the field names of sensor_msgs/CameraInfo (k, d, r, p)."""
        k = self.K
        p = np.hstack([k, np.zeros((3, 1))])
        return {
            "frame_id": frame_id,
            "width": self.width,
            "height": self.height,
            "distortion_model": "plumb_bob",
            "d": [0.0] * 5,
            "k": k.ravel().tolist(),
            "r": np.eye(3).ravel().tolist(),
            "p": p.ravel().tolist(),
            "binning_x": 0,
            "binning_y": 0,
        }

    def normalise(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> normalised image coordinates (N, 2), i.e. (X/Z, Y/Z)."""
        px = np.asarray(pixels, dtype=float)
        return np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy], axis=1)

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Normalised coordinates (N, 2) -> pixels (N, 2)."""
        xy = np.asarray(xy, dtype=float)
        return np.stack([xy[:, 0] * self.fx + self.cx, xy[:, 1] * self.fy + self.cy], axis=1)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Camera-frame 3D points (N, 3) -> pixels (N, 2)."""
        p = np.asarray(points_camera, dtype=float)
        return self.to_pixels(p[:, :2] / p[:, 2:3])
