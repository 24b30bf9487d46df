"""Synthetic downward camera over the textured deck: plane-to-image homography + defocus + noise.

Geometry (protocol.frames conventions): world NED, body FRD, quaternion (x, y, z, w) body -> world,
camera at the centre of mass with the mounting ``r_body_camera`` of :mod:`services.flow_estimator.camera`.
The deck is the horizontal plane z = z_G; its texture is fixed to the deck and moves with it, its
origin at the deck position (x_G, y_G, z_G). A deck point with texture coordinates (u, v) (metres,
u along world x, v along world y) is X = deck + (u, v, 0); in the camera it is

    p_c = R_wc^T (X - c) = R_wc^T [e1 e2 d] (u, v, 1)^T,   d = deck - c,   R_wc = R r_body_camera

so the texture-pixel to image-pixel homography of level L (texel a = metres_per_pixel * 2**L) is

    H_L = K R_wc^T [a e1, a e2, d]                                              (R1)

applied with cv2.warpPerspective (bilinear, wrap-around tiling). The level follows the ground
sampling distance h / (f cos^3 tilt) at the image centre, blending two levels (trilinear mip
mapping) so that the appearance changes smoothly with height. Then a Gaussian defocus blur
(the paper defocuses the camera to low-pass the images) and Gaussian sensor noise, deterministic for
(seed, frame_index).

An optional finite square pad (``pad_size_m``) carries the texture and lies on an unbounded ground
plane at the same height with another texture that stays fixed in the world.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from services.flow_estimator.camera import CameraModel
from services.flow_estimator.imu import quat_to_matrix

from .texture import Texture, default_texture

__all__ = ["Renderer"]

_E3 = np.array([0.0, 0.0, 1.0])


class Renderer:
    """Renders 8-bit grey images of the deck seen by the downward camera.

    Parameters
    ----------
    width, height : image size (pixels).
    fov_deg : horizontal field of view (deg); square pixels, centred principal point.
    texture : deck texture (default: :func:`default_texture` of ``seed``).
    blur_sigma_px : Gaussian defocus blur (pixels), 0 for none.
    noise_std : additive Gaussian noise (grey levels), 0 for none.
    seed : seeds the default texture and the noise (noise is a function of (seed, frame_index)).
    mounting : camera -> body rotation (3x3), default x_c = body y, y_c = -body x, z_c = body z.
    mip_blend : blend the two nearest pyramid levels (smooth with height; costs a second warp).
    pad_size_m : side of a finite square pad (centred on the deck origin) that carries ``texture``;
        outside it the ground (same plane, fixed in the world) shows ``ground_texture``. None: the
        textured deck fills the view.
    ground_texture : texture outside the pad (default: the random board of seed + 1).
    lod_bias : added to the mip level (log2 of texel size / ground sampling distance); > 0 blurs.
    """

    def __init__(
        self,
        width: int = 320,
        height: int = 240,
        fov_deg: float = 30.0,
        texture: Texture | None = None,
        blur_sigma_px: float = 1.0,
        noise_std: float = 1.0,
        seed: int = 0,
        mounting: np.ndarray | None = None,
        mip_blend: bool = True,
        pad_size_m: float | None = None,
        ground_texture: Texture | None = None,
        lod_bias: float = 0.0,
    ) -> None:
        self.camera = CameraModel.from_fov(width, height, fov_deg, mounting)
        self.texture = texture if texture is not None else default_texture(seed)
        self.blur_sigma_px = float(blur_sigma_px)
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.mip_blend = bool(mip_blend)
        self.lod_bias = float(lod_bias)
        self.pad_size_m = pad_size_m
        self.ground_texture = ground_texture
        if pad_size_m is not None and ground_texture is None:
            self.ground_texture = default_texture(seed + 1)
        self._size = (int(width), int(height))
        self._noise = np.empty((height, width), np.float32)  # reused: one Renderer per thread

    # -- camera description ------------------------------------------------------------------
    def intrinsics(self) -> CameraModel:
        """The camera model: fx, fy, cx, cy, width, height, r_body_camera, ``.K``, ``.camera_info()``."""
        return self.camera

    def camera_info(self) -> dict[str, Any]:
        """CameraInfo-like dict (sensor_msgs/CameraInfo field names: k, d = 0, r = I, p)."""
        return self.camera.camera_info()

    # -- geometry ----------------------------------------------------------------------------
    def camera_rotation(self, quaternion_body_to_world: Sequence[float] | np.ndarray) -> np.ndarray:
        """R_wc = R_wb r_body_camera (camera -> world)."""
        return quat_to_matrix(quaternion_body_to_world) @ self.camera.r_body_camera

    def project_world(
        self, points_world: np.ndarray, position_world: Sequence[float], quaternion_body_to_world: Sequence[float]
    ) -> np.ndarray:
        """Pinhole projection of world points (N, 3) to pixels (N, 2) (the renderer's reference)."""
        r_wc = self.camera_rotation(quaternion_body_to_world)
        pc = (np.asarray(points_world, float) - np.asarray(position_world, float)) @ r_wc
        return self.camera.project(pc)

    def _homography(
        self, texture: Texture, level: int, r_wc: np.ndarray, origin: np.ndarray, position: np.ndarray
    ) -> np.ndarray:
        """(R1): texture pixels of ``level`` -> image pixels, texture origin at world ``origin``."""
        a = texture.texel_m(level)
        d = origin - position
        # Texture periodicity: move the origin by whole periods so that the nadir falls in the
        # first tile; with the wrap-around margin of the padded levels (texture.WRAP_PAD) the whole
        # footprint then samples in range (cv2's fast path); BORDER_WRAP covers anything beyond.
        px, py = texture.period_m
        d[0] += px * math.floor((position[0] - origin[0]) / px)
        d[1] += py * math.floor((position[1] - origin[1]) / py)
        m = np.column_stack([a * np.array([1.0, 0.0, 0.0]), a * np.array([0.0, 1.0, 0.0]), d])
        return self.camera.K @ r_wc.T @ m  # (R1)

    @staticmethod
    def _unpad(texture: Texture) -> np.ndarray:
        """Texture-pixel shift from the padded array to the tile: (j, i) = (j_pad - pad, i_pad - pad)."""
        p = float(texture.pad)
        return np.array([[1.0, 0.0, -p], [0.0, 1.0, -p], [0.0, 0.0, 1.0]])

    def _warp(self, texture: Texture, r_wc: np.ndarray, origin: np.ndarray, position: np.ndarray) -> np.ndarray:
        """Warp the texture (with mip selection / blending) into a float32 image."""
        h = origin[2] - position[2]
        cos_t = float(r_wc[:, 2] @ _E3)  # cos of the tilt of the optical axis
        if h <= 0.0 or cos_t <= 0.05:
            raise ValueError("the deck must be below the camera and in front of it")
        gsd = h / (self.camera.fx * cos_t**3)  # metres per pixel at the image centre
        lvl = texture.level_for(gsd * 2.0**self.lod_bias)
        l0 = math.floor(lvl)
        frac = lvl - l0 if self.mip_blend else 0.0
        if frac > 0.5 and not self.mip_blend:
            l0 += 1
        out = self._warp_level(texture, l0, r_wc, origin, position)
        if frac > 1e-3 and l0 + 1 < len(texture.levels):
            out2 = self._warp_level(texture, l0 + 1, r_wc, origin, position)
            out = cv2.addWeighted(out, 1.0 - frac, out2, frac, 0.0, dtype=cv2.CV_32F)
        else:
            out = out.astype(np.float32)
        return out

    def _warp_level(
        self, texture: Texture, level: int, r_wc: np.ndarray, origin: np.ndarray, position: np.ndarray
    ) -> np.ndarray:
        hmg = self._homography(texture, level, r_wc, origin, position) @ self._unpad(texture)
        return cv2.warpPerspective(
            texture.padded[level], hmg, self._size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
        )

    # -- rendering ---------------------------------------------------------------------------
    def render(
        self,
        position_world: Sequence[float] | np.ndarray,
        quaternion_body_to_world: Sequence[float] | np.ndarray,
        deck_position_world: Sequence[float] | np.ndarray,
        frame_index: int = 0,
    ) -> np.ndarray:
        """Image (height, width) uint8 of the deck for the camera pose and deck position (world NED).

        ``deck_position_world`` = (x_G, y_G, z_G): the texture origin, moving with the deck; the
        deck must be below the camera (z_G > z). Noise depends only on (seed, frame_index).
        """
        pos = np.asarray(position_world, dtype=float)
        deck = np.asarray(deck_position_world, dtype=float)
        r_wc = self.camera_rotation(quaternion_body_to_world)
        img = self._warp(self.texture, r_wc, deck, pos)
        if self.pad_size_m is not None:
            assert self.ground_texture is not None
            ground_origin = np.array([0.0, 0.0, deck[2]])
            ground = self._warp(self.ground_texture, r_wc, ground_origin, pos)
            mask = self._pad_mask(r_wc, deck, pos)
            img = np.where(mask, img, ground)
        if self.blur_sigma_px > 0.0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px)
        noise: np.ndarray | float = 0.0
        if self.noise_std > 0.0:
            cv2.setRNGSeed(self._noise_seed(frame_index))
            # (OpenCV's stub asks for Scalar sequences for the mean and std; floats are what it takes)
            noise = cv2.randn(self._noise, 0.0, self.noise_std)  # type: ignore[call-overload]
        # One pass: the sum, rounded to nearest and saturated to 0..255 (a separate clip and cast
        # cost nine times as much, 136 against 15 us at 320x240).
        return cv2.add(img, noise, dtype=cv2.CV_8U)

    def _noise_seed(self, frame_index: int) -> int:
        key = f"{self.seed}:{int(frame_index)}".encode()
        return zlib.crc32(key) & 0x7FFFFFFF

    def _pad_mask(self, r_wc: np.ndarray, deck: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """Boolean image mask of the pad (square of side pad_size_m centred on the deck origin)."""
        assert self.pad_size_m is not None
        half = 0.5 * self.pad_size_m
        corners = deck + np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
        pc = (corners - pos) @ r_wc
        px = self.camera.project(pc)
        mask = np.zeros(self._size[::-1], np.uint8)
        cv2.fillConvexPoly(mask, np.round(px * 16).astype(np.int32), 1, lineType=cv2.LINE_AA, shift=4)
        return mask.astype(bool)
