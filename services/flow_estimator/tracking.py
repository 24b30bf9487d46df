"""Pyramidal Lucas-Kanade point tracking (Section VI: "a pyramidal implementation of the
Lucas-Kanade algorithm") with an initial guess per point.

Tracking starts from a per-point prediction (cv2.OPTFLOW_USE_INITIAL_FLOW), so the search only has
to absorb the prediction error, not the whole flow.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["LKParams", "LKTracker", "image_contrast"]


@dataclass(frozen=True)
class LKParams:
    """Lucas-Kanade settings."""

    win_size: int = 17  # window side (pixels)
    max_level: int = 3  # pyramid levels above the base (4 levels in all)
    max_iter: int = 30  # iterations per level
    eps: float = 0.01  # stop when the update is below eps (pixels)
    min_eig_threshold: float = 1e-4  # reject windows without texture (OpenCV's normalised bound)


class LKTracker:
    """Thin stateless wrapper around cv2.calcOpticalFlowPyrLK."""

    def __init__(self, params: LKParams | None = None) -> None:
        self.params = params or LKParams()
        p = self.params
        self._win = (p.win_size, p.win_size)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, p.max_iter, p.eps)

    def track(
        self, prev: np.ndarray, nxt: np.ndarray, p0: np.ndarray, p1_guess: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Track points ``p0`` (N, 2) of the older frame into the newer one starting from ``p1_guess``.

        Returns (p1 (N, 2) float32, ok (N,) bool, min_eig (N,) float32): min_eig is the smaller
        eigenvalue of the window's gradient matrix (OpenCV-normalised); the variance of a track
        under sensor noise scales as its inverse.
        """
        p0 = np.ascontiguousarray(p0, dtype=np.float32).reshape(-1, 1, 2)
        p1: np.ndarray = np.ascontiguousarray(p1_guess, dtype=np.float32).reshape(-1, 1, 2).copy()
        p1, st, err = cv2.calcOpticalFlowPyrLK(
            prev,
            nxt,
            p0,
            p1,
            winSize=self._win,
            maxLevel=self.params.max_level,
            criteria=self._criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW | cv2.OPTFLOW_LK_GET_MIN_EIGENVALS,
            minEigThreshold=self.params.min_eig_threshold,
        )
        return p1.reshape(-1, 2), st.reshape(-1).astype(bool), err.reshape(-1)


def image_contrast(image: np.ndarray) -> float:
    """Robust contrast measure (grey levels): std of a 4x-subsampled high-pass of the image.

    A blank or uniform image gives ~the sensor noise; a textured one tens of grey levels.
    """
    sub = image[::4, ::4].astype(np.float32)
    hp = sub[1:, 1:] - sub[:-1, :-1]
    return float(np.std(hp)) / np.sqrt(2.0)
