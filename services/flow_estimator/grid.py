"""Fixed grid of track points inside the aperture (Section VI: 210 points in a 30 deg aperture).

The aperture is a cone of full angle ``aperture_deg`` around the optical axis (half angle 15 deg by
default, which for a 30 deg horizontal field of view touches the left and right image edges),
clipped to the image less a margin that keeps the Lucas-Kanade window inside the frame.
"""

from __future__ import annotations

import math

import numpy as np

from .camera import CameraModel

__all__ = ["aperture_grid"]


def _square_grid(cam: CameraModel, spacing: float, tan_half: float, margin: float) -> np.ndarray:
    nx = int(cam.width / spacing) + 2
    ny = int(cam.height / spacing) + 2
    gx = cam.cx + spacing * np.arange(-nx, nx + 1)
    gy = cam.cy + spacing * np.arange(-ny, ny + 1)
    xx, yy = np.meshgrid(gx, gy)
    p = np.stack([xx.ravel(), yy.ravel()], axis=1)
    inside = (
        (p[:, 0] >= margin)
        & (p[:, 0] <= cam.width - 1 - margin)
        & (p[:, 1] >= margin)
        & (p[:, 1] <= cam.height - 1 - margin)
    )
    xn = cam.normalise(p)
    inside &= np.hypot(xn[:, 0], xn[:, 1]) <= tan_half
    return p[inside]


def aperture_grid(
    cam: CameraModel, n_points: int = 210, aperture_deg: float = 30.0, margin_px: float = 10.0
) -> np.ndarray:
    """Regular square grid of exactly ``n_points`` pixel positions (N, 2) float32 in the aperture.

    The grid is centred on the principal point; its spacing is the largest giving at least
    ``n_points`` points, and the surplus points farthest from the centre are dropped.
    """
    if n_points < 3:
        raise ValueError("need at least 3 points")
    tan_half = math.tan(math.radians(aperture_deg) / 2.0)
    lo, hi = 1.0, float(max(cam.width, cam.height))
    if len(_square_grid(cam, lo, tan_half, margin_px)) < n_points:
        raise ValueError("aperture too small for the requested number of points")
    for _ in range(40):  # bisection on the spacing
        mid = 0.5 * (lo + hi)
        if len(_square_grid(cam, mid, tan_half, margin_px)) >= n_points:
            lo = mid
        else:
            hi = mid
    p = _square_grid(cam, lo, tan_half, margin_px)
    r = np.hypot(p[:, 0] - cam.cx, p[:, 1] - cam.cy)
    ang = np.arctan2(p[:, 1] - cam.cy, p[:, 0] - cam.cx)
    order = np.lexsort((ang, r))
    return np.ascontiguousarray(p[np.sort(order[:n_points])], dtype=np.float32)
